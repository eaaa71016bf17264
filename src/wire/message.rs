//! The messages as JSON (serde) types: HTTP bodies and JSON samples on Zenoh.
//!
//! Field names and meanings are those of `proto/tracker/v1/tracker.proto`; the JSON differs from
//! proto3's canonical mapping in three documented ways: a frame's payload is one of the keys
//! `image`, `raw_image`, `detections` (an array of boxes), `samples` (an array of arrays) or
//! `occupancy`; bytes are base64 strings; `mode` is `"particle"` or `"occupancy"`.
//! `timestamp_ns` is a number or a decimal string (JavaScript clients cannot hold every u64).

use serde::{Deserialize, Deserializer, Serialize};
use utoipa::ToSchema;

use super::error::ErrorCode;

/// An axis-aligned box, centre and size in pixels (vision_msgs/BoundingBox2D).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BoundingBox2D {
    pub center_x: f64,
    pub center_y: f64,
    #[schema(minimum = 0.0)]
    pub size_x: f64,
    #[schema(minimum = 0.0)]
    pub size_y: f64,
}

/// One detector box.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Detection {
    pub bbox: BoundingBox2D,
    /// Class name; empty or absent: the session's default class.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub class_id: String,
    /// The detector's raw score (the session's calibration maps it to P(box is real)).
    pub score: f64,
    /// Covariance of (center_x, center_y, size_x, size_y), pixels²: 16 values (row-major 4×4),
    /// 4 (the diagonal) or none; symmetric with a non-negative diagonal.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    #[schema(max_items = 16)]
    pub covariance: Vec<f64>,
}

/// An encoded image (foxglove.CompressedImage).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CompressedImage {
    /// `"png"` or `"jpeg"` (`"jpg"` too, any case).
    #[schema(pattern = "^([Pp][Nn][Gg]|[Jj][Pp][Ee]?[Gg])$")]
    pub format: String,
    /// The file's bytes, base64.
    #[serde(with = "base64_bytes")]
    #[schema(value_type = String, format = Byte)]
    pub data: Vec<u8>,
}

/// Raw pixels (foxglove.RawImage): maps in `mono8`, `mono16` or `32FC1` (little-endian), or a
/// camera frame in `rgb8`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RawImage {
    #[serde(deserialize_with = "whole_u32")]
    #[schema(minimum = 1)]
    pub width: u32,
    #[serde(deserialize_with = "whole_u32")]
    #[schema(minimum = 1)]
    pub height: u32,
    /// `mono8`, `mono16`, `32FC1` or `rgb8`.
    #[schema(pattern = "^(mono8|mono16|32FC1|rgb8)$")]
    pub encoding: String,
    /// Bytes per row; 0 or absent: tightly packed.
    #[serde(default, deserialize_with = "whole_u32")]
    pub step: u32,
    #[serde(with = "base64_bytes")]
    #[schema(value_type = String, format = Byte)]
    pub data: Vec<u8>,
}

/// Per-pixel occupancy probabilities, row-major from the top-left corner.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OccupancyMap {
    #[serde(deserialize_with = "whole_u32")]
    #[schema(minimum = 1)]
    pub width: u32,
    #[serde(deserialize_with = "whole_u32")]
    #[schema(minimum = 1)]
    pub height: u32,
    /// `width × height` values in [0, 1].
    #[schema(min_items = 1)]
    pub probability: Vec<f32>,
}

/// A frame's one payload.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Payload {
    /// A camera frame (colour PNG or JPEG: occupancy sessions run their network on it), or a
    /// grayscale PNG, which occupancy sessions read as a probability map (value / max).
    Image(CompressedImage),
    RawImage(RawImage),
    /// One pass of the detector (at most `limits.max_detections` boxes, 4,096 by default).
    Detections(Vec<Detection>),
    /// K Monte-Carlo passes of the detector (at most `limits.max_samples`, 64 by default).
    Samples(Vec<Vec<Detection>>),
    Occupancy(OccupancyMap),
}

/// A frame into a session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Frame {
    /// Session id; may be left out where the path or key expression names the session.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub session: String,
    /// Strictly increasing within a session. Absent: the service numbers the frame in arrival
    /// order (one after the session's last accepted frame).
    #[serde(
        default,
        deserialize_with = "opt_whole",
        skip_serializing_if = "Option::is_none"
    )]
    #[schema(value_type = Option<i64>, minimum = 0)]
    pub sequence: Option<u64>,
    /// Capture time, nanoseconds (any origin, increasing); a number or a decimal string.
    /// Absent: the arrival time (nanoseconds since the Unix epoch, or one more than the
    /// session's last timestamp if the clock has not passed it).
    #[serde(
        default,
        deserialize_with = "opt_whole",
        skip_serializing_if = "Option::is_none"
    )]
    #[schema(value_type = Option<i64>, minimum = 0)]
    pub timestamp_ns: Option<u64>,
    #[serde(flatten)]
    pub payload: Payload,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Particle,
    Occupancy,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Particle => "particle",
            Mode::Occupancy => "occupancy",
        }
    }
}

/// One tracked object (Autoware TrackedObject).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Track {
    /// Stable within the session, never reused.
    pub id: u64,
    /// UUID (Autoware object_id) derived from the session and the id.
    pub object_id: String,
    pub class_id: String,
    pub bbox: BoundingBox2D,
    /// Covariance of (center_x, center_y, size_x, size_y), pixels², row-major 4×4.
    pub covariance: Vec<f64>,
    /// Velocity of the box centre, pixels per second.
    pub velocity_x: f64,
    pub velocity_y: f64,
    pub existence_probability: f64,
    /// Frames since the track was born.
    pub age_frames: u32,
}

/// A session's tracks after one frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrackUpdate {
    pub session: String,
    pub sequence: u64,
    pub timestamp_ns: u64,
    pub mode: Mode,
    pub tracks: Vec<Track>,
}

/// An occupancy frame's uncertainty map, 8-bit (0 = certain, 255 = u of 1).
#[derive(Clone, Debug, PartialEq)]
pub struct UncertaintyMap {
    pub session: String,
    pub sequence: u64,
    pub timestamp_ns: u64,
    pub width: u32,
    pub height: u32,
    /// `width × height` bytes, row-major.
    pub u8: Vec<u8>,
}

/// `POST /v1/sessions`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SessionSpec {
    /// Letters, digits, `_`, `-`, `.`, not only dots; at most 64 bytes. Absent: the service
    /// picks one.
    #[serde(default)]
    #[schema(
        pattern = "^[A-Za-z0-9_.-]*[A-Za-z0-9_-][A-Za-z0-9_.-]*$",
        max_length = 64
    )]
    pub id: Option<String>,
    /// Absent: the service's default mode.
    #[serde(default)]
    pub mode: Option<Mode>,
    /// Seed of the session's random draws. Absent: 0.
    #[serde(default, deserialize_with = "opt_whole")]
    #[schema(value_type = Option<i64>, minimum = 0)]
    pub seed: Option<u64>,
    /// Tracker settings: the keys of the tracker config file's section for the mode
    /// (`[particle]`/`[baseline]` or `[occupancy]`), plus for particle sessions `variant`
    /// (`"particle"` or `"baseline"`) and `default_class`. Absent: the service's defaults.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub config: Option<serde_json::Map<String, serde_json::Value>>,
}

/// A session as the API shows it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SessionInfo {
    pub id: String,
    pub mode: Mode,
    pub seed: u64,
    /// The tracker settings the session was created with (as given).
    #[schema(value_type = Object)]
    pub config: serde_json::Map<String, serde_json::Value>,
    /// Frames accepted into the queue.
    pub frames_accepted: u64,
    /// Frames the tracker has processed.
    pub frames_processed: u64,
    /// Frames dropped after acceptance (queue overflow).
    pub frames_dropped: u64,
    /// Frames that never arrived: sequence numbers the session's frames skipped that no drop
    /// here explains (lost on the way, e.g. while the service was cut off from its router).
    pub frames_missing: u64,
    /// Frames waiting.
    pub queued: u64,
    /// Sequence number of the last accepted frame. After a restart with `--state-dir`: the
    /// last frame the restored state includes, so a client resends the frames after it.
    pub last_sequence: Option<u64>,
    /// With a state dir: the last frame the newest snapshot written to disk includes, what a
    /// restart would restore (null before one is written, or while it holds no frame). A
    /// client that must survive a restart keeps the frames after it for resending.
    pub snapshot_sequence: Option<u64>,
    /// Tracks in the latest update.
    pub tracks: u64,
    /// Seconds since the last frame.
    pub idle_s: f64,
    /// Time from the last processed frame's arrival to the publication of its update,
    /// milliseconds (null before the first frame).
    pub latency_ms: Option<f64>,
    /// Set when (almost) every box the session has seen is below the level at which a box can
    /// start a track: the calibration or threshold does not fit the detector's scores (with
    /// the scores seen and the setting at fault). Also logged once, as a warning.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_misfit: Option<String>,
}

/// Every error body: `{"error": {"code": "...", "message": "..."}}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable, machine-readable: one of the codes of `docs/SERVICE.md`'s error table.
    pub code: ErrorCode,
    pub message: String,
}

/// The answer to an accepted frame (`POST .../frames` without `wait`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FrameAccepted {
    pub session: String,
    pub sequence: u64,
    /// Frames waiting in the session's queue, this one included.
    pub queued: u64,
}

/// The largest whole number the API takes: the OpenAPI document's integers are `int64`.
pub const MAX_WHOLE: u64 = i64::MAX as u64;

/// A whole number as JSON writes it: `7`, `7.0` (JSON Schema's integers include it) or a
/// decimal string `"7"` (JavaScript clients cannot hold every 64-bit integer).
#[derive(Deserialize)]
#[serde(untagged)]
enum WholeNumber {
    Number(u64),
    Float(f64),
    Text(String),
}

impl WholeNumber {
    /// The number, if it is whole and in 0..=`max`.
    fn value<E: serde::de::Error>(self, max: u64) -> Result<u64, E> {
        let out_of_range = |shown: &dyn std::fmt::Display| {
            E::custom(format!("{shown} is not a whole number from 0 to {max}"))
        };
        let n = match &self {
            WholeNumber::Number(n) => Some(*n),
            // Whole floats up to 2^53 are exact; beyond, a float names no one integer.
            WholeNumber::Float(f)
                if f.fract() == 0.0 && (0.0..=9_007_199_254_740_992.0).contains(f) =>
            {
                Some(*f as u64)
            }
            WholeNumber::Float(_) => None,
            WholeNumber::Text(s) => s.trim().parse().ok(),
        };
        match (n, self) {
            (Some(n), _) if n <= max => Ok(n),
            (_, WholeNumber::Number(n)) => Err(out_of_range(&n)),
            (_, WholeNumber::Float(f)) => Err(out_of_range(&f)),
            (_, WholeNumber::Text(s)) => Err(out_of_range(&format!("\"{s}\""))),
        }
    }
}

/// An optional whole number up to [`MAX_WHOLE`] (sequence numbers, timestamps, seeds).
pub fn opt_whole<'de, D: Deserializer<'de>>(d: D) -> Result<Option<u64>, D::Error> {
    Option::<WholeNumber>::deserialize(d)?
        .map(|w| w.value(MAX_WHOLE))
        .transpose()
}

/// A whole number that fits a u32 (image sizes), `7.0` included.
pub(crate) fn whole_u32<'de, D: Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    let n = WholeNumber::deserialize(d)?.value(u64::from(u32::MAX))?;
    Ok(u32::try_from(n).expect("checked against u32::MAX"))
}

mod base64_bytes {
    use base64::engine::general_purpose::STANDARD;
    use base64::Engine;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(bytes: &[u8], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&STANDARD.encode(bytes))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<u8>, D::Error> {
        let text = String::deserialize(d)?;
        STANDARD.decode(text).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_in_json_names_its_payload_by_key() {
        let f: Frame = serde_json::from_str(
            r#"{"sequence": 3, "timestamp_ns": "300000000",
                "detections": [{"bbox": {"center_x": 10, "center_y": 20, "size_x": 4, "size_y": 8},
                                "score": 0.9}]}"#,
        )
        .unwrap();
        assert_eq!(f.sequence, Some(3));
        assert_eq!(f.timestamp_ns, Some(300_000_000));
        let Payload::Detections(d) = &f.payload else {
            panic!("{f:?}")
        };
        assert_eq!(d[0].bbox.size_y, 8.0);
        let back: Frame = serde_json::from_str(&serde_json::to_string(&f).unwrap()).unwrap();
        assert_eq!(back, f);
    }

    #[test]
    fn images_travel_as_base64() {
        let f = Frame {
            session: "s".into(),
            sequence: Some(1),
            timestamp_ns: Some(0),
            payload: Payload::Image(CompressedImage {
                format: "png".into(),
                data: vec![0, 1, 254, 255],
            }),
        };
        let text = serde_json::to_string(&f).unwrap();
        assert!(text.contains(r#""data":"AAH+/w==""#), "{text}");
        assert_eq!(serde_json::from_str::<Frame>(&text).unwrap(), f);
    }
}
