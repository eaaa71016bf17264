//! Conversions, all of them: protobuf ↔ JSON types, and JSON types → validated core inputs,
//! core outputs → JSON types.
//!
//! A frame is checked here completely (sizes, limits, NaNs, the payload's fit with the
//! session's mode) before any tracker sees it, so a bad frame can never leave a session half
//! stepped: the session either takes the whole frame or none of it.

use std::collections::BTreeMap;

use thiserror::Error;

use super::error::ErrorCode;
use super::message::{
    BoundingBox2D, CompressedImage, Detection, Frame, Mode, OccupancyMap as MapMsg, Payload,
    RawImage, SessionSpec, Track, TrackUpdate, UncertaintyMap,
};
use super::{encoding, pb};
use crate::core::calibration::logit;
use crate::core::geometry::{BoxCxcywh, BoxXywh};
use crate::core::occupancy::map::{MapError, OccupancyMap};
use crate::core::occupancy::tracker::TrackReport as OccupancyTrack;
use crate::core::particle::tracker::{Detection as CoreDetection, TrackReport as ParticleTrack};
use crate::formats::occupancy::{self, DecodeError};
use crate::inference::boxes::{centre_variance, BoxDetections};

/// What a frame may hold at most (the service's `[limits]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameLimits {
    pub max_image_pixels: u64,
    pub max_detections: usize,
    pub max_samples: usize,
    pub max_classes: usize,
}

/// Why a frame is refused. Each variant has a stable [`code`](FrameError::code).
#[derive(Debug, Error)]
pub enum FrameError {
    #[error("malformed frame: {0}")]
    Malformed(String),
    #[error("a frame of {got} bytes is larger than the limit of {limit} bytes")]
    TooLarge { got: usize, limit: usize },
    #[error("frames are application/json, application/protobuf (or application/x-protobuf), image/png or image/jpeg (unset: JSON over HTTP, protobuf over Zenoh); got \"{0}\"")]
    UnsupportedMedia(String),
    #[error("the frame has no payload (one of image, raw_image, detections, samples, occupancy)")]
    MissingPayload,
    #[error("the frame names session \"{body}\" but was sent to session \"{path}\"")]
    SessionMismatch { path: String, body: String },
    #[error("pass {pass}, box {index}: {what}")]
    InvalidDetection {
        pass: usize,
        index: usize,
        what: String,
    },
    #[error("{got} detections in one pass, more than the limit of {limit}")]
    TooManyDetections { got: usize, limit: usize },
    #[error("{got} Monte-Carlo passes, more than the limit of {limit}")]
    TooManySamples { got: usize, limit: usize },
    #[error("{got} classes in one frame, more than the limit of {limit}")]
    TooManyClasses { got: usize, limit: usize },
    #[error("a {mode} session cannot take a {payload} payload")]
    WrongPayload {
        mode: &'static str,
        payload: &'static str,
    },
    #[error("image of {width} × {height} = {pixels} pixels is more than the limit of {limit}")]
    ImageTooLarge {
        width: u64,
        height: u64,
        pixels: u64,
        limit: u64,
    },
    #[error("image format \"{0}\" is not supported here (an occupancy session reads PNG maps)")]
    UnsupportedImage(String),
    #[error("raw image: {0}")]
    InvalidRawImage(String),
    #[error("image: {0}")]
    InvalidImage(#[from] DecodeError),
    #[error("camera image: {0}")]
    InvalidCamera(String),
    #[error("occupancy map: {0}")]
    InvalidMap(#[from] MapError),
}

impl FrameError {
    /// Stable, machine-readable name of the error (HTTP bodies, drop reasons on Zenoh).
    pub fn code(&self) -> ErrorCode {
        match self {
            FrameError::Malformed(_) => ErrorCode::MalformedFrame,
            FrameError::UnsupportedMedia(_) => ErrorCode::UnsupportedMediaType,
            FrameError::TooLarge { .. } => ErrorCode::PayloadTooLarge,
            FrameError::MissingPayload => ErrorCode::MissingPayload,
            FrameError::SessionMismatch { .. } => ErrorCode::SessionMismatch,
            FrameError::InvalidDetection { .. } => ErrorCode::InvalidDetection,
            FrameError::TooManyDetections { .. } => ErrorCode::TooManyDetections,
            FrameError::TooManySamples { .. } => ErrorCode::TooManySamples,
            FrameError::TooManyClasses { .. } => ErrorCode::TooManyClasses,
            FrameError::WrongPayload { .. } => ErrorCode::WrongPayload,
            FrameError::ImageTooLarge { .. } => ErrorCode::ImageTooLarge,
            FrameError::UnsupportedImage(_) => ErrorCode::UnsupportedImage,
            FrameError::InvalidRawImage(_)
            | FrameError::InvalidImage(_)
            | FrameError::InvalidCamera(_) => ErrorCode::InvalidImage,
            FrameError::InvalidMap(_) => ErrorCode::InvalidMap,
        }
    }
}

/// A frame's validated content, ready for the trackers.
#[derive(Clone, Debug, PartialEq)]
pub enum FrameContent {
    /// One detector pass, by class (every class of the frame, in name order).
    Boxes(BTreeMap<String, Vec<CoreDetection>>),
    /// K passes, by class: every class gets all K passes (empty where it had no box).
    Samples(BTreeMap<String, Vec<Vec<CoreDetection>>>),
    Occupancy(OccupancyMap),
    /// A camera frame, decoded to `width × height` interleaved RGB: an occupancy session runs
    /// its occupancy network on it.
    Camera {
        width: usize,
        height: usize,
        rgb: Vec<u8>,
    },
}

/// A validated frame whose place in its session may still be open: what the client left out
/// (`None`), the session fills in when it queues the frame ([`CheckedFrame::numbered`]).
#[derive(Clone, Debug, PartialEq)]
pub struct CheckedFrame {
    pub sequence: Option<u64>,
    pub timestamp_ns: Option<u64>,
    pub content: FrameContent,
    /// Boxes of zero width or height, left out (detectors emit a few; no tracker can use them).
    pub skipped_boxes: usize,
}

impl CheckedFrame {
    /// The frame at its place in the session.
    pub fn numbered(self, sequence: u64, timestamp_ns: u64) -> FrameInput {
        FrameInput {
            sequence,
            timestamp_ns,
            content: self.content,
            skipped_boxes: self.skipped_boxes,
        }
    }
}

/// A validated frame at its place in its session.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameInput {
    pub sequence: u64,
    pub timestamp_ns: u64,
    pub content: FrameContent,
    /// Boxes of zero width or height, left out (detectors emit a few; no tracker can use them).
    pub skipped_boxes: usize,
}

impl Payload {
    pub fn kind(&self) -> &'static str {
        match self {
            Payload::Image(_) => "image",
            Payload::RawImage(_) => "raw_image",
            Payload::Detections(_) => "detections",
            Payload::Samples(_) => "samples",
            Payload::Occupancy(_) => "occupancy",
        }
    }
}

/// Checks a frame against the session's mode and the limits and converts it.
pub fn frame_input(
    frame: Frame,
    mode: Mode,
    default_class: &str,
    limits: &FrameLimits,
) -> Result<CheckedFrame, FrameError> {
    let mut skipped_boxes = 0;
    let content = match (mode, frame.payload) {
        (Mode::Particle, Payload::Detections(boxes)) => {
            let pass = detection_pass(&boxes, 0, default_class, limits, &mut skipped_boxes)?;
            let mut by_class: BTreeMap<String, Vec<CoreDetection>> = BTreeMap::new();
            for (class, d) in pass {
                by_class.entry(class).or_default().push(d);
            }
            check_classes(by_class.len(), limits)?;
            FrameContent::Boxes(by_class)
        }
        (Mode::Particle, Payload::Samples(passes)) => {
            if passes.len() > limits.max_samples {
                return Err(FrameError::TooManySamples {
                    got: passes.len(),
                    limit: limits.max_samples,
                });
            }
            let mut checked = Vec::with_capacity(passes.len());
            for (p, boxes) in passes.iter().enumerate() {
                checked.push(detection_pass(
                    boxes,
                    p,
                    default_class,
                    limits,
                    &mut skipped_boxes,
                )?);
            }
            let mut by_class: BTreeMap<String, Vec<Vec<CoreDetection>>> = BTreeMap::new();
            for (p, pass) in checked.into_iter().enumerate() {
                for (class, d) in pass {
                    by_class
                        .entry(class)
                        .or_insert_with(|| vec![Vec::new(); passes.len()])[p]
                        .push(d);
                }
            }
            check_classes(by_class.len(), limits)?;
            FrameContent::Samples(by_class)
        }
        (Mode::Particle, Payload::Image(image)) => image_content(&image, false, limits)?,
        (Mode::Particle, Payload::RawImage(raw)) if raw.encoding == "rgb8" => {
            FrameContent::Camera {
                width: raw.width as usize,
                height: raw.height as usize,
                rgb: raw_rgb(&raw, limits)?,
            }
        }
        (Mode::Particle, Payload::RawImage(raw)) => {
            return Err(FrameError::InvalidRawImage(format!(
                "a particle session takes camera images: encoding \"rgb8\", got \"{}\"",
                raw.encoding
            )))
        }
        (Mode::Particle, Payload::Occupancy(_)) => {
            return Err(FrameError::WrongPayload {
                mode: "particle",
                payload: "occupancy",
            })
        }
        (Mode::Occupancy, Payload::Occupancy(map)) => {
            FrameContent::Occupancy(occupancy_map(map, limits)?)
        }
        (Mode::Occupancy, Payload::Image(image)) => image_content(&image, true, limits)?,
        (Mode::Occupancy, Payload::RawImage(raw)) if raw.encoding == "rgb8" => {
            FrameContent::Camera {
                width: raw.width as usize,
                height: raw.height as usize,
                rgb: raw_rgb(&raw, limits)?,
            }
        }
        (Mode::Occupancy, Payload::RawImage(raw)) => {
            FrameContent::Occupancy(raw_map(&raw, limits)?)
        }
        (Mode::Occupancy, p @ (Payload::Detections(_) | Payload::Samples(_))) => {
            return Err(FrameError::WrongPayload {
                mode: "occupancy",
                payload: p.kind(),
            })
        }
    };
    Ok(CheckedFrame {
        sequence: frame.sequence,
        timestamp_ns: frame.timestamp_ns,
        content,
        skipped_boxes,
    })
}

/// How close to 0 or 1 a camera detector's peak may come before its logit is taken.
const CAMERA_PEAK_CLAMP: f64 = 1e-6;

/// A box detector's output as the particle trackers' frame content, by detector class name
/// (only `tracked` classes, when given): K sample passes when `monte_carlo` and the detector
/// drew samples, else the mean boxes with their centre-form variance. Scores become
/// logit(peak) (see [`crate::formats::particle::CameraDetector`]). Boxes without area are left
/// out and counted in the second value.
pub fn camera_boxes(
    detections: &BoxDetections,
    classes: &[String],
    tracked: Option<&[String]>,
    monte_carlo: bool,
) -> (FrameContent, usize) {
    let keep = |class: usize| {
        let name = &classes[class];
        tracked.is_none_or(|t| t.contains(name))
    };
    // Peaks are clamped to [1e-6, 1 − 1e-6] first, tighter than `logit`'s own 1e-9: an f32
    // heatmap saturates at 1.0 (and steps by 6e-8 below it) for confident peaks, and their
    // scores have always been logit(1 − 1e-6) ≈ 13.8; logit's clamp alone would give 20.7.
    let peak_score = |p: f32| logit(f64::from(p).clamp(CAMERA_PEAK_CLAMP, 1.0 - CAMERA_PEAK_CLAMP));
    let mut skipped = 0;
    let mut core = |b: &[f64; 4], score: f32, variance_px2: Option<[f64; 4]>| {
        let bbox = BoxCxcywh {
            cx: 0.5 * (b[0] + b[2]),
            cy: 0.5 * (b[1] + b[3]),
            w: b[2] - b[0],
            h: b[3] - b[1],
        };
        if bbox.has_area() {
            Some(CoreDetection {
                bbox,
                score: peak_score(score),
                variance_px2,
            })
        } else {
            skipped += 1;
            None
        }
    };
    if monte_carlo && !detections.samples.is_empty() {
        let k = detections.samples.len();
        let mut by_class: BTreeMap<String, Vec<Vec<CoreDetection>>> = BTreeMap::new();
        for d in detections.detections.iter().filter(|d| keep(d.class)) {
            by_class
                .entry(classes[d.class].clone())
                .or_insert_with(|| vec![Vec::new(); k]);
        }
        for (pass, set) in detections.samples.iter().enumerate() {
            for b in set.iter().filter(|b| keep(b.class)) {
                if let Some(d) = core(&b.box_xyxy, b.score, None) {
                    if let Some(passes) = by_class.get_mut(&classes[b.class]) {
                        passes[pass].push(d);
                    }
                }
            }
        }
        (FrameContent::Samples(by_class), skipped)
    } else {
        let mut by_class: BTreeMap<String, Vec<CoreDetection>> = BTreeMap::new();
        for d in detections.detections.iter().filter(|d| keep(d.class)) {
            let variance = Some(centre_variance(&d.cov_xyxy));
            if let Some(c) = core(&d.box_xyxy, d.score, variance) {
                by_class
                    .entry(classes[d.class].clone())
                    .or_default()
                    .push(c);
            }
        }
        (FrameContent::Boxes(by_class), skipped)
    }
}

fn check_classes(got: usize, limits: &FrameLimits) -> Result<(), FrameError> {
    if got > limits.max_classes {
        return Err(FrameError::TooManyClasses {
            got,
            limit: limits.max_classes,
        });
    }
    Ok(())
}

/// One pass's boxes as core detections with their class; zero-area boxes are counted and left
/// out; anything not finite, negative, or a malformed covariance refuses the frame.
fn detection_pass(
    boxes: &[Detection],
    pass: usize,
    default_class: &str,
    limits: &FrameLimits,
    skipped: &mut usize,
) -> Result<Vec<(String, CoreDetection)>, FrameError> {
    if boxes.len() > limits.max_detections {
        return Err(FrameError::TooManyDetections {
            got: boxes.len(),
            limit: limits.max_detections,
        });
    }
    let mut out = Vec::with_capacity(boxes.len());
    for (index, d) in boxes.iter().enumerate() {
        let invalid = |what: &str| FrameError::InvalidDetection {
            pass,
            index,
            what: what.to_string(),
        };
        let b = d.bbox;
        if ![b.center_x, b.center_y, b.size_x, b.size_y]
            .iter()
            .all(|v| v.is_finite())
        {
            return Err(invalid("box is not finite"));
        }
        if b.size_x < 0.0 || b.size_y < 0.0 {
            return Err(invalid("box size is negative"));
        }
        if !d.score.is_finite() {
            return Err(invalid("score is not finite"));
        }
        let variance_px2 = match d.covariance.len() {
            0 => None,
            4 => Some([
                d.covariance[0],
                d.covariance[1],
                d.covariance[2],
                d.covariance[3],
            ]),
            16 => Some([
                d.covariance[0],
                d.covariance[5],
                d.covariance[10],
                d.covariance[15],
            ]),
            n => {
                return Err(invalid(&format!(
                    "covariance needs 16 values (4×4) or 4 (its diagonal), got {n}"
                )))
            }
        };
        if !d.covariance.iter().all(|v| v.is_finite())
            || variance_px2.is_some_and(|v| v.iter().any(|&x| x < 0.0))
        {
            return Err(invalid(
                "covariance must be finite with a non-negative diagonal",
            ));
        }
        if d.class_id.len() > 64 {
            return Err(invalid("class_id is longer than 64 bytes"));
        }
        if b.size_x == 0.0 || b.size_y == 0.0 {
            *skipped += 1;
            continue;
        }
        let class = if d.class_id.is_empty() {
            default_class.to_string()
        } else {
            d.class_id.clone()
        };
        out.push((
            class,
            CoreDetection {
                bbox: BoxCxcywh {
                    cx: b.center_x,
                    cy: b.center_y,
                    w: b.size_x,
                    h: b.size_y,
                },
                score: d.score,
                variance_px2,
            },
        ));
    }
    Ok(out)
}

fn check_pixels(width: u64, height: u64, limits: &FrameLimits) -> Result<(), FrameError> {
    let pixels = width.saturating_mul(height);
    if pixels > limits.max_image_pixels {
        return Err(FrameError::ImageTooLarge {
            width,
            height,
            pixels,
            limit: limits.max_image_pixels,
        });
    }
    Ok(())
}

fn occupancy_map(map: MapMsg, limits: &FrameLimits) -> Result<OccupancyMap, FrameError> {
    check_pixels(u64::from(map.width), u64::from(map.height), limits)?;
    Ok(OccupancyMap::new(
        map.width as usize,
        map.height as usize,
        map.probability,
    )?)
}

/// An encoded image for an occupancy session: a grayscale PNG is a probability map (value /
/// max); a colour PNG or a JPEG is a camera frame for the occupancy network.
/// A PNG or JPEG payload: a grayscale PNG is an occupancy map when `maps` (occupancy
/// sessions), anything else a camera frame.
fn image_content(
    image: &CompressedImage,
    maps: bool,
    limits: &FrameLimits,
) -> Result<FrameContent, FrameError> {
    let png = image.format.eq_ignore_ascii_case("png");
    if !png
        && !image.format.eq_ignore_ascii_case("jpeg")
        && !image.format.eq_ignore_ascii_case("jpg")
    {
        return Err(FrameError::UnsupportedImage(image.format.clone()));
    }
    if png {
        // The PNG header (signature, IHDR length and type, then width and height, big-endian,
        // bit depth, colour type): refuse a hostile size before the decoder allocates anything.
        if let Some(size) = image.data.get(16..24) {
            let width = u32::from_be_bytes([size[0], size[1], size[2], size[3]]);
            let height = u32::from_be_bytes([size[4], size[5], size[6], size[7]]);
            check_pixels(u64::from(width), u64::from(height), limits)?;
        }
        // Colour type 0: grayscale, no alpha.
        if maps && (image.data.get(25) == Some(&0) || image.data.len() < 26) {
            return Ok(FrameContent::Occupancy(occupancy::decode_png(&image.data)?));
        }
    }
    let reader = ::image::ImageReader::new(std::io::Cursor::new(&image.data))
        .with_guessed_format()
        .map_err(|e| FrameError::InvalidCamera(e.to_string()))?;
    let (width, height) = reader
        .into_dimensions()
        .map_err(|e| FrameError::InvalidCamera(e.to_string()))?;
    check_pixels(u64::from(width), u64::from(height), limits)?;
    let decoded = ::image::load_from_memory(&image.data)
        .map_err(|e| FrameError::InvalidCamera(e.to_string()))?
        .to_rgb8();
    Ok(FrameContent::Camera {
        width: width as usize,
        height: height as usize,
        rgb: decoded.into_raw(),
    })
}

/// An `rgb8` raw image's pixels, rows packed.
fn raw_rgb(raw: &RawImage, limits: &FrameLimits) -> Result<Vec<u8>, FrameError> {
    check_pixels(u64::from(raw.width), u64::from(raw.height), limits)?;
    let (width, height) = (raw.width as usize, raw.height as usize);
    if width == 0 || height == 0 {
        return Err(FrameError::InvalidRawImage(
            "an image needs at least one pixel".into(),
        ));
    }
    let row = width * 3;
    let step = if raw.step == 0 {
        row
    } else {
        raw.step as usize
    };
    let needed = step * (height - 1) + row;
    if step < row || raw.data.len() < needed {
        return Err(FrameError::InvalidRawImage(format!(
            "{width} × {height} rgb8 with step {step} needs {needed} bytes, got {}",
            raw.data.len()
        )));
    }
    Ok((0..height)
        .flat_map(|y| raw.data[y * step..y * step + row].iter().copied())
        .collect())
}

fn raw_map(raw: &RawImage, limits: &FrameLimits) -> Result<OccupancyMap, FrameError> {
    let (width, height) = (raw.width as usize, raw.height as usize);
    check_pixels(u64::from(raw.width), u64::from(raw.height), limits)?;
    let bytes_per_pixel = match raw.encoding.as_str() {
        "mono8" => 1,
        "mono16" => 2,
        "32FC1" => 4,
        other => {
            return Err(FrameError::InvalidRawImage(format!(
                "encoding must be mono8, mono16, 32FC1 (maps) or rgb8 (a camera frame), got \"{other}\""
            )))
        }
    };
    let row = width * bytes_per_pixel;
    let step = if raw.step == 0 {
        row
    } else {
        raw.step as usize
    };
    if step < row {
        return Err(FrameError::InvalidRawImage(format!(
            "step {step} is shorter than a row of {row} bytes"
        )));
    }
    let needed = if height == 0 {
        0
    } else {
        step * (height - 1) + row
    };
    if raw.data.len() < needed {
        return Err(FrameError::InvalidRawImage(format!(
            "{width} × {height} {} with step {step} needs {needed} bytes, got {}",
            raw.encoding,
            raw.data.len()
        )));
    }
    let mut probability = Vec::with_capacity(width * height);
    for y in 0..height {
        let line = &raw.data[y * step..y * step + row];
        match bytes_per_pixel {
            1 => probability.extend(line.iter().map(|&v| f32::from(v) / 255.0)),
            2 => probability.extend(
                line.chunks_exact(2)
                    .map(|c| f32::from(u16::from_le_bytes([c[0], c[1]])) / 65535.0),
            ),
            _ => probability.extend(
                line.chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            ),
        }
    }
    Ok(OccupancyMap::new(width, height, probability)?)
}

/// The Autoware-style 16-byte object id of a track: a UUID (version 8, RFC 9562 variant) made
/// of a hash of the session id and the track id, so it is the same on every run and transport.
pub fn object_id(session: &str, id: u64) -> [u8; 16] {
    let h = crate::core::rng::fnv1a(session);
    let mut out = [0; 16];
    out[..8].copy_from_slice(&h.to_be_bytes());
    out[8..].copy_from_slice(&id.to_be_bytes());
    out[6] = (out[6] & 0x0f) | 0x80;
    out[8] = (out[8] & 0x3f) | 0x80;
    out
}

fn uuid_text(bytes: &[u8; 16]) -> String {
    // Written out digit by digit: every published track carries one, every frame.
    const HEX: &[u8; 16] = b"0123456789abcdef";
    let mut text = String::with_capacity(36);
    for (i, b) in bytes.iter().enumerate() {
        if matches!(i, 4 | 6 | 8 | 10) {
            text.push('-');
        }
        text.push(char::from(HEX[usize::from(b >> 4)]));
        text.push(char::from(HEX[usize::from(b & 15)]));
    }
    text
}

fn uuid_bytes(text: &str) -> Vec<u8> {
    let hex: String = text.chars().filter(|c| *c != '-').collect();
    (0..hex.len() / 2)
        .filter_map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok())
        .collect()
}

fn diagonal(v: [f64; 4]) -> Vec<f64> {
    let mut c = vec![0.0; 16];
    for (i, x) in v.into_iter().enumerate() {
        c[i * 5] = x;
    }
    c
}

/// A particle tracker's report as a track of `class`.
pub fn particle_track(session: &str, class: &str, t: &ParticleTrack) -> Track {
    Track {
        id: t.id,
        object_id: uuid_text(&object_id(session, t.id)),
        class_id: class.to_string(),
        bbox: BoundingBox2D {
            center_x: t.bbox.cx,
            center_y: t.bbox.cy,
            size_x: t.bbox.w,
            size_y: t.bbox.h,
        },
        covariance: diagonal(t.variance_px2),
        velocity_x: t.velocity_px_s[0],
        velocity_y: t.velocity_px_s[1],
        existence_probability: t.existence,
        age_frames: t.age_frames,
    }
}

/// An occupancy tracker's report (class "object": the occupancy network has no classes).
pub fn occupancy_track(session: &str, t: &OccupancyTrack) -> Track {
    Track {
        id: t.id,
        object_id: uuid_text(&object_id(session, t.id)),
        class_id: "object".into(),
        bbox: BoundingBox2D {
            center_x: t.cx,
            center_y: t.cy,
            size_x: t.w,
            size_y: t.h,
        },
        covariance: t.box_covariance.iter().flatten().copied().collect(),
        velocity_x: t.vx,
        velocity_y: t.vy,
        existence_probability: t.existence,
        age_frames: t.age,
    }
}

/// A track's box in the MOTChallenge layout (top-left corner and size), converted exactly as
/// `tracker replay` converts it.
pub fn track_box(t: &Track) -> BoxXywh {
    BoxCxcywh {
        cx: t.bbox.center_x,
        cy: t.bbox.center_y,
        w: t.bbox.size_x,
        h: t.bbox.size_y,
    }
    .to_xywh()
}

// ---- protobuf ↔ JSON types ----

fn pb_box(b: Option<pb::BoundingBox2D>) -> BoundingBox2D {
    let b = b.unwrap_or_default();
    BoundingBox2D {
        center_x: b.center_x,
        center_y: b.center_y,
        size_x: b.size_x,
        size_y: b.size_y,
    }
}

fn box_pb(b: BoundingBox2D) -> pb::BoundingBox2D {
    pb::BoundingBox2D {
        center_x: b.center_x,
        center_y: b.center_y,
        size_x: b.size_x,
        size_y: b.size_y,
    }
}

fn pb_detections(set: pb::DetectionSet) -> Vec<Detection> {
    set.detections
        .into_iter()
        .map(|d| Detection {
            bbox: pb_box(d.bbox),
            class_id: d.class_id,
            score: d.score,
            covariance: d.covariance,
        })
        .collect()
}

fn detections_pb(boxes: &[Detection]) -> pb::DetectionSet {
    pb::DetectionSet {
        detections: boxes
            .iter()
            .map(|d| pb::Detection {
                bbox: Some(box_pb(d.bbox)),
                class_id: d.class_id.clone(),
                score: d.score,
                covariance: d.covariance.clone(),
            })
            .collect(),
    }
}

impl TryFrom<pb::Frame> for Frame {
    type Error = FrameError;

    fn try_from(f: pb::Frame) -> Result<Self, FrameError> {
        use pb::frame::Payload as P;
        let payload = match f.payload.ok_or(FrameError::MissingPayload)? {
            P::Image(i) => Payload::Image(CompressedImage {
                format: i.format,
                data: i.data,
            }),
            P::RawImage(r) => Payload::RawImage(RawImage {
                width: r.width,
                height: r.height,
                encoding: r.encoding,
                step: r.step,
                data: r.data,
            }),
            P::Detections(d) => Payload::Detections(pb_detections(d)),
            P::Samples(s) => Payload::Samples(s.samples.into_iter().map(pb_detections).collect()),
            P::Occupancy(m) => Payload::Occupancy(MapMsg {
                width: m.width,
                height: m.height,
                probability: m.probability,
            }),
        };
        Ok(Frame {
            session: f.session,
            sequence: f.sequence,
            timestamp_ns: f.timestamp_ns,
            payload,
        })
    }
}

impl From<&Frame> for pb::Frame {
    fn from(f: &Frame) -> Self {
        use pb::frame::Payload as P;
        let payload = match &f.payload {
            Payload::Image(i) => P::Image(pb::CompressedImage {
                format: i.format.clone(),
                data: i.data.clone(),
            }),
            Payload::RawImage(r) => P::RawImage(pb::RawImage {
                width: r.width,
                height: r.height,
                encoding: r.encoding.clone(),
                step: r.step,
                data: r.data.clone(),
            }),
            Payload::Detections(d) => P::Detections(detections_pb(d)),
            Payload::Samples(s) => P::Samples(pb::DetectionSamples {
                samples: s.iter().map(|p| detections_pb(p)).collect(),
            }),
            Payload::Occupancy(m) => P::Occupancy(pb::OccupancyMap {
                width: m.width,
                height: m.height,
                probability: m.probability.clone(),
            }),
        };
        pb::Frame {
            session: f.session.clone(),
            sequence: f.sequence,
            timestamp_ns: f.timestamp_ns,
            payload: Some(payload),
        }
    }
}

impl TryFrom<pb::SessionConfig> for SessionSpec {
    type Error = String;

    /// `config_json` must be empty or a JSON object; mode 0 means the service's default.
    fn try_from(c: pb::SessionConfig) -> Result<Self, String> {
        let mode = match pb::Mode::try_from(c.mode) {
            Ok(pb::Mode::Unspecified) => None,
            Ok(pb::Mode::Particle) => Some(Mode::Particle),
            Ok(pb::Mode::Occupancy) => Some(Mode::Occupancy),
            Err(_) => return Err(format!("mode {} is not a Mode", c.mode)),
        };
        let config = if c.config_json.trim().is_empty() {
            None
        } else {
            Some(
                serde_json::from_str(&c.config_json)
                    .map_err(|e| format!("config_json is not a JSON object: {e}"))?,
            )
        };
        Ok(SessionSpec {
            id: (!c.id.is_empty()).then_some(c.id),
            mode,
            seed: (c.seed != 0).then_some(c.seed),
            config,
        })
    }
}

fn mode_pb(mode: Mode) -> pb::Mode {
    match mode {
        Mode::Particle => pb::Mode::Particle,
        Mode::Occupancy => pb::Mode::Occupancy,
    }
}

impl From<&TrackUpdate> for pb::TrackUpdate {
    fn from(u: &TrackUpdate) -> Self {
        pb::TrackUpdate {
            session: u.session.clone(),
            sequence: u.sequence,
            timestamp_ns: u.timestamp_ns,
            mode: mode_pb(u.mode) as i32,
            tracks: u
                .tracks
                .iter()
                .map(|t| pb::Track {
                    id: t.id,
                    object_id: uuid_bytes(&t.object_id),
                    class_id: t.class_id.clone(),
                    bbox: Some(box_pb(t.bbox)),
                    covariance: t.covariance.clone(),
                    velocity_x: t.velocity_x,
                    velocity_y: t.velocity_y,
                    existence_probability: t.existence_probability,
                    age_frames: t.age_frames,
                })
                .collect(),
        }
    }
}

/// Why a protobuf track update cannot be read back (clients and tests read what the service
/// publishes).
#[derive(Debug, Error, PartialEq, Eq)]
#[error("track update: mode {0} is neither particle nor occupancy")]
pub struct UnknownMode(pub i32);

impl TryFrom<pb::TrackUpdate> for TrackUpdate {
    type Error = UnknownMode;

    fn try_from(u: pb::TrackUpdate) -> Result<Self, UnknownMode> {
        let mode = match pb::Mode::try_from(u.mode) {
            Ok(pb::Mode::Particle) => Mode::Particle,
            Ok(pb::Mode::Occupancy) => Mode::Occupancy,
            _ => return Err(UnknownMode(u.mode)),
        };
        Ok(TrackUpdate {
            session: u.session,
            sequence: u.sequence,
            timestamp_ns: u.timestamp_ns,
            mode,
            tracks: u
                .tracks
                .into_iter()
                .map(|t| Track {
                    id: t.id,
                    object_id: t
                        .object_id
                        .as_slice()
                        .try_into()
                        .map(uuid_text)
                        .unwrap_or_default(),
                    class_id: t.class_id,
                    bbox: pb_box(t.bbox),
                    covariance: t.covariance,
                    velocity_x: t.velocity_x,
                    velocity_y: t.velocity_y,
                    existence_probability: t.existence_probability,
                    age_frames: t.age_frames,
                })
                .collect(),
        })
    }
}

impl UncertaintyMap {
    /// As protobuf: raw bytes, or (with `png`) the PNG encoding instead.
    pub fn to_pb(&self, png: bool) -> pb::UncertaintyMap {
        let (u8, png) = if png {
            (Vec::new(), self.png())
        } else {
            (self.u8.clone(), Vec::new())
        };
        pb::UncertaintyMap {
            session: self.session.clone(),
            sequence: self.sequence,
            timestamp_ns: self.timestamp_ns,
            width: self.width,
            height: self.height,
            u8,
            png,
        }
    }

    /// The map as an 8-bit grayscale PNG.
    pub fn png(&self) -> Vec<u8> {
        occupancy::encode_uncertainty_png(self.width as usize, self.height as usize, &self.u8)
    }
}

/// A frame's image as a file to show: (media type, bytes). A compressed image as it came, a
/// raw `rgb8` one as PNG; `None` for anything else (maps, boxes) or a raw image whose size
/// does not match its data (a frame that passed [`frame_input`] always matches).
pub fn image_file(frame: &Frame) -> Option<(&'static str, Vec<u8>)> {
    match &frame.payload {
        Payload::Image(image) => {
            let media = if image.format.eq_ignore_ascii_case("png") {
                encoding::PNG
            } else {
                encoding::JPEG
            };
            Some((media, image.data.clone()))
        }
        Payload::RawImage(raw) if raw.encoding == "rgb8" => {
            let (w, h) = (raw.width as usize, raw.height as usize);
            let row = w.checked_mul(3)?;
            let step = if raw.step == 0 {
                row
            } else {
                raw.step as usize
            };
            if step < row || raw.data.len() < step.checked_mul(h.checked_sub(1)?)? + row {
                return None;
            }
            let mut rgb = Vec::with_capacity(row * h);
            for y in 0..h {
                rgb.extend_from_slice(&raw.data[y * step..y * step + row]);
            }
            let mut png = Vec::new();
            ::image::ImageEncoder::write_image(
                ::image::codecs::png::PngEncoder::new(&mut png),
                &rgb,
                raw.width,
                raw.height,
                ::image::ExtendedColorType::Rgb8,
            )
            .ok()?;
            Some((encoding::PNG, png))
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::decode::{decode_frame, FrameEncoding};
    use prost::Message;

    const LIMITS: FrameLimits = FrameLimits {
        max_image_pixels: 1 << 20,
        max_detections: 8,
        max_samples: 4,
        max_classes: 2,
    };

    fn detection(cx: f64, size: f64, class: &str) -> Detection {
        Detection {
            bbox: BoundingBox2D {
                center_x: cx,
                center_y: 50.0,
                size_x: size,
                size_y: size,
            },
            class_id: class.into(),
            score: 1.5,
            covariance: Vec::new(),
        }
    }

    fn frame(payload: Payload) -> Frame {
        Frame {
            session: String::new(),
            sequence: Some(1),
            timestamp_ns: Some(0),
            payload,
        }
    }

    #[test]
    fn protobuf_frames_round_trip_through_the_json_types() {
        let f = Frame {
            session: "s1".into(),
            sequence: Some(7),
            timestamp_ns: Some(123),
            payload: Payload::Samples(vec![
                vec![detection(10.0, 4.0, "car")],
                vec![detection(11.0, 4.0, "")],
            ]),
        };
        let bytes = pb::Frame::from(&f).encode_to_vec();
        let back = Frame::try_from(pb::Frame::decode(bytes.as_slice()).unwrap()).unwrap();
        assert_eq!(back, f);
    }

    #[test]
    fn a_frame_without_numbers_stays_without_them_on_both_encodings() {
        let f = Frame {
            sequence: None,
            timestamp_ns: None,
            ..frame(Payload::Detections(vec![detection(10.0, 4.0, "car")]))
        };
        let bytes = pb::Frame::from(&f).encode_to_vec();
        let back = Frame::try_from(pb::Frame::decode(bytes.as_slice()).unwrap()).unwrap();
        assert_eq!(back, f);
        // Sequence 0 is a number, not an absence.
        let zero = Frame {
            sequence: Some(0),
            ..f.clone()
        };
        let bytes = pb::Frame::from(&zero).encode_to_vec();
        let back = Frame::try_from(pb::Frame::decode(bytes.as_slice()).unwrap()).unwrap();
        assert_eq!(back.sequence, Some(0));
        let json: Frame =
            serde_json::from_str(r#"{"detections": [], "timestamp_ns": "5"}"#).unwrap();
        assert_eq!((json.sequence, json.timestamp_ns), (None, Some(5)));
        let whole: Frame = serde_json::from_str(r#"{"detections": [], "sequence": 3.0}"#).unwrap();
        assert_eq!(whole.sequence, Some(3));
        let decode = |text: &str| decode_frame(text.as_bytes(), FrameEncoding::Json);
        assert!(decode(r#"{"detections": [{"bbox": [1, 2, 3, 4], "score": 1}]}"#).is_err());
        assert!(decode(r#"[null, 1, 2]"#).is_err());
        assert!(decode(r#"{"samples": [[{"bbox": {"center_x": 1, "center_y": 2, "size_x": 3, "size_y": 4}, "score": 1, "covariance": [1, 1, 1, 1]}]]}"#).is_ok());
        for bad in [
            r#"{"detections": [], "sequence": 3.5}"#,
            r#"{"detections": [], "sequence": -1}"#,
        ] {
            assert!(serde_json::from_str::<Frame>(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn boxes_are_grouped_by_class_and_zero_area_boxes_skipped() {
        let f = frame(Payload::Detections(vec![
            detection(10.0, 4.0, "car"),
            detection(20.0, 0.0, "car"),
            detection(30.0, 4.0, ""),
            detection(40.0, 4.0, "pedestrian"),
        ]));
        let input = frame_input(f, Mode::Particle, "car", &LIMITS).unwrap();
        assert_eq!(input.skipped_boxes, 1);
        let FrameContent::Boxes(by_class) = input.content else {
            panic!()
        };
        assert_eq!(by_class["car"].len(), 2);
        assert_eq!(by_class["pedestrian"].len(), 1);
        assert_eq!(by_class["car"][0].bbox.cx, 10.0);
    }

    #[test]
    fn every_class_gets_every_pass() {
        let f = frame(Payload::Samples(vec![
            vec![detection(10.0, 4.0, "car")],
            vec![detection(40.0, 4.0, "pedestrian")],
        ]));
        let FrameContent::Samples(by_class) = frame_input(f, Mode::Particle, "car", &LIMITS)
            .unwrap()
            .content
        else {
            panic!()
        };
        assert_eq!(
            by_class["car"].iter().map(Vec::len).collect::<Vec<_>>(),
            [1, 0]
        );
        assert_eq!(
            by_class["pedestrian"]
                .iter()
                .map(Vec::len)
                .collect::<Vec<_>>(),
            [0, 1]
        );
    }

    #[test]
    fn bad_frames_get_their_codes() {
        let code = |payload: Payload, mode: Mode| {
            frame_input(frame(payload), mode, "car", &LIMITS)
                .unwrap_err()
                .code()
        };
        let mut nan = detection(10.0, 4.0, "");
        nan.bbox.center_y = f64::NAN;
        assert_eq!(
            code(Payload::Detections(vec![nan]), Mode::Particle),
            "invalid_detection"
        );
        let mut cov = detection(10.0, 4.0, "");
        cov.covariance = vec![1.0; 5];
        assert_eq!(
            code(Payload::Detections(vec![cov]), Mode::Particle),
            "invalid_detection"
        );
        assert_eq!(
            code(
                Payload::Detections(vec![detection(1.0, 1.0, ""); 9]),
                Mode::Particle
            ),
            "too_many_detections"
        );
        assert_eq!(
            code(
                Payload::Detections(vec![
                    detection(1.0, 1.0, "a"),
                    detection(1.0, 1.0, "b"),
                    detection(1.0, 1.0, "c")
                ]),
                Mode::Particle
            ),
            "too_many_classes"
        );
        let map = MapMsg {
            width: 4,
            height: 2,
            probability: vec![0.5; 7],
        };
        assert_eq!(
            code(Payload::Occupancy(map.clone()), Mode::Occupancy),
            "invalid_map"
        );
        assert_eq!(
            code(Payload::Occupancy(map), Mode::Particle),
            "wrong_payload"
        );
        let png = CompressedImage {
            format: "png".into(),
            data: vec![1, 2, 3],
        };
        assert_eq!(
            code(Payload::Image(png.clone()), Mode::Particle),
            "invalid_image"
        );
        assert_eq!(code(Payload::Image(png), Mode::Occupancy), "invalid_image");
        let huge = RawImage {
            width: 1 << 16,
            height: 1 << 16,
            encoding: "mono8".into(),
            step: 0,
            data: Vec::new(),
        };
        assert_eq!(
            code(Payload::RawImage(huge), Mode::Occupancy),
            "image_too_large"
        );
    }

    #[test]
    fn raw_images_become_maps_with_row_padding() {
        let raw = RawImage {
            width: 2,
            height: 2,
            encoding: "mono8".into(),
            step: 3,
            data: vec![0, 255, 9, 51, 102],
        };
        let FrameContent::Occupancy(map) = frame_input(
            frame(Payload::RawImage(raw)),
            Mode::Occupancy,
            "car",
            &LIMITS,
        )
        .unwrap()
        .content
        else {
            panic!()
        };
        assert_eq!(map.probabilities(), [0.0, 1.0, 0.2, 0.4]);
    }

    #[test]
    fn object_ids_are_version_8_uuids_that_read_back() {
        let id = object_id("kitti_0006", 42);
        assert_eq!(id[6] >> 4, 8);
        assert_eq!(id[8] >> 6, 2);
        assert_eq!(uuid_bytes(&uuid_text(&id)), id);
        assert_eq!(
            uuid_text(&[0xab; 16]),
            "abababab-abab-abab-abab-abababababab"
        );
        assert_ne!(object_id("kitti_0006", 43), id);
        assert_ne!(object_id("kitti_0007", 42), id);
    }
}
