//! Bytes in: the one reader of a transport's media type and the one decoder of frames (HTTP
//! bodies, Zenoh samples) and of session specs (HTTP bodies). The shells hand over the bytes and
//! the type they came with, and get typed messages back.
//!
//! Both transports name encodings alike: `application/json`, `application/protobuf` (or
//! `application/x-protobuf`), `image/png`, `image/jpeg`, case-insensitive, parameters (and a
//! Zenoh schema after `;`) ignored. They differ in one thing, what an unset type means: an HTTP
//! body without a `Content-Type` is JSON, as everywhere in the HTTP API (the OpenAPI document
//! gives JSON bodies); a Zenoh sample without an encoding (Zenoh's default, `zenoh/bytes`) is
//! protobuf, the encoding the service publishes in.

use thiserror::Error;

use super::convert::FrameError;
use super::error::ErrorCode;
use super::message::{CompressedImage, Frame, Payload, SessionSpec};
use super::{encoding, pb};

/// The transport a message came by.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Transport {
    Http,
    Zenoh,
}

impl Transport {
    /// The transport's name in metric labels and logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Http => "http",
            Transport::Zenoh => "zenoh",
        }
    }
}

/// How a frame's bytes are encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameEncoding {
    Json,
    Protobuf,
    /// A bare camera image or PNG map: the frame's numbers come from elsewhere or the service.
    Image(ImageFormat),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ImageFormat {
    Png,
    Jpeg,
}

/// Zenoh's name of an unset encoding (`Encoding::ZENOH_BYTES`, the default).
const ZENOH_UNSET: &str = "zenoh/bytes";

impl FrameEncoding {
    /// The encoding a frame came in by: `media` is an HTTP `Content-Type` or the text of a
    /// Zenoh sample's encoding (`None` or empty: none was set, which reads as the transport's
    /// default, see the [module](self) docs). Anything else is `unsupported_media_type`.
    pub fn of(transport: Transport, media: Option<&str>) -> Result<Self, FrameError> {
        let kind = media.map(media_kind).unwrap_or_default();
        Ok(match (kind.as_str(), transport) {
            ("", Transport::Http) | (encoding::JSON, _) => FrameEncoding::Json,
            ("" | ZENOH_UNSET, Transport::Zenoh) | (encoding::PROTOBUF | LEGACY_PROTOBUF, _) => {
                FrameEncoding::Protobuf
            }
            (encoding::PNG, _) => FrameEncoding::Image(ImageFormat::Png),
            (encoding::JPEG, _) => FrameEncoding::Image(ImageFormat::Jpeg),
            _ => {
                return Err(FrameError::UnsupportedMedia(
                    media.unwrap_or_default().to_string(),
                ))
            }
        })
    }
}

/// The older name of protobuf bodies, still sent by many HTTP clients.
const LEGACY_PROTOBUF: &str = "application/x-protobuf";

/// A media type's `type/subtype`, lower case, without parameters (or a Zenoh schema).
fn media_kind(media: &str) -> String {
    media
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase()
}

/// A frame from its bytes: the one decoder of HTTP bodies and Zenoh samples. A bare image
/// becomes a frame without numbers (the caller may set them).
pub fn decode_frame(bytes: &[u8], encoding: FrameEncoding) -> Result<Frame, FrameError> {
    use prost::Message as _;
    match encoding {
        FrameEncoding::Json => {
            let malformed = |e: serde_json::Error| FrameError::Malformed(format!("JSON: {e}"));
            let value: serde_json::Value = serde_json::from_slice(bytes).map_err(malformed)?;
            check_json_shape(&value)?;
            serde_json::from_value(value).map_err(malformed)
        }
        FrameEncoding::Protobuf => Frame::try_from(
            pb::Frame::decode(bytes)
                .map_err(|e| FrameError::Malformed(format!("protobuf: {e}")))?,
        ),
        FrameEncoding::Image(format) => Ok(Frame {
            session: String::new(),
            sequence: None,
            timestamp_ns: None,
            payload: Payload::Image(CompressedImage {
                format: match format {
                    ImageFormat::Png => "png",
                    ImageFormat::Jpeg => "jpeg",
                }
                .into(),
                data: bytes.to_vec(),
            }),
        }),
    }
}

/// Objects where the schema has objects: serde would also read a struct from an array of its
/// fields (`"bbox": [1, 2, 3, 4]`), which the OpenAPI document does not allow. The frame, each
/// box and each of `bbox`, `image`, `raw_image` and `occupancy` must be JSON objects;
/// `detections` holds boxes, `samples` arrays of boxes. Other keys are left to serde (unknown
/// top-level keys are ignored, as the schema allows; the inner structs refuse theirs).
fn check_json_shape(value: &serde_json::Value) -> Result<(), FrameError> {
    json_shape(value)
        .map_err(|(at, what)| FrameError::Malformed(format!("JSON: frame{at} must be {what}")))
}

/// [`check_json_shape`]'s walk. The error's path below `value` is built on the way out, so a
/// well-formed frame costs no allocation.
fn json_shape(value: &serde_json::Value) -> Result<(), (String, &'static str)> {
    use serde_json::Value;
    let Value::Object(fields) = value else {
        return Err((String::new(), "an object"));
    };
    for (key, v) in fields {
        let below = |(at, what): (String, &'static str)| (format!(".{key}{at}"), what);
        match (key.as_str(), v) {
            ("detections", Value::Array(boxes)) => {
                for (i, b) in boxes.iter().enumerate() {
                    json_shape(b).map_err(|(at, what)| below((format!("[{i}]{at}"), what)))?;
                }
            }
            ("samples", Value::Array(passes)) => {
                for (p, pass) in passes.iter().enumerate() {
                    let Value::Array(boxes) = pass else {
                        return Err(below((format!("[{p}]"), "an array of boxes")));
                    };
                    for (i, b) in boxes.iter().enumerate() {
                        json_shape(b)
                            .map_err(|(at, what)| below((format!("[{p}][{i}]{at}"), what)))?;
                    }
                }
            }
            ("bbox" | "image" | "raw_image" | "occupancy", v) => json_shape(v).map_err(below)?,
            _ => {}
        }
    }
    Ok(())
}

/// Why a session spec (`POST /v1/sessions`) cannot be read.
#[derive(Debug, Error)]
pub enum SpecError {
    #[error("sessions are created from application/json or a protobuf SessionConfig (application/protobuf or application/x-protobuf); got \"{0}\"")]
    UnsupportedMedia(String),
    #[error("session spec: {0}")]
    Malformed(String),
}

impl SpecError {
    pub fn code(&self) -> ErrorCode {
        match self {
            SpecError::UnsupportedMedia(_) => ErrorCode::UnsupportedMediaType,
            SpecError::Malformed(_) => ErrorCode::MalformedBody,
        }
    }
}

/// A session spec from an HTTP body and its `Content-Type` (`None`: unset, JSON): a JSON object
/// (or `null`), or a protobuf `tracker.v1.SessionConfig`. An empty body (or only whitespace),
/// whatever its type, means every default, as `null` does.
pub fn decode_session_spec(bytes: &[u8], media: Option<&str>) -> Result<SessionSpec, SpecError> {
    use prost::Message as _;
    if bytes.iter().all(u8::is_ascii_whitespace) {
        return Ok(SessionSpec::default());
    }
    let malformed = |e: String| SpecError::Malformed(e);
    match FrameEncoding::of(Transport::Http, media) {
        Ok(FrameEncoding::Json) => {
            // An object or null, as the schema says (serde would also take an array of the
            // fields).
            match serde_json::from_slice(bytes).map_err(|e| malformed(e.to_string()))? {
                serde_json::Value::Null => Ok(SessionSpec::default()),
                value @ serde_json::Value::Object(_) => {
                    serde_json::from_value(value).map_err(|e| malformed(e.to_string()))
                }
                _ => Err(malformed("a session spec is a JSON object".into())),
            }
        }
        Ok(FrameEncoding::Protobuf) => {
            let config = pb::SessionConfig::decode(bytes).map_err(|e| malformed(e.to_string()))?;
            SessionSpec::try_from(config).map_err(malformed)
        }
        Ok(FrameEncoding::Image(_)) | Err(_) => Err(SpecError::UnsupportedMedia(
            media.map(media_kind).unwrap_or_default(),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn media_types_read_alike_on_both_transports_but_for_the_unset_one() {
        use FrameEncoding::{Image, Json, Protobuf};
        let png = Image(ImageFormat::Png);
        for (media, http, zenoh) in [
            (None, Some(Json), Some(Protobuf)),
            (Some(""), Some(Json), Some(Protobuf)),
            (Some("zenoh/bytes"), None, Some(Protobuf)),
            (Some("application/json"), Some(Json), Some(Json)),
            (
                Some("Application/JSON; charset=utf-8"),
                Some(Json),
                Some(Json),
            ),
            (Some("application/protobuf"), Some(Protobuf), Some(Protobuf)),
            (
                Some("application/protobuf;tracker.v1.Frame"),
                Some(Protobuf),
                Some(Protobuf),
            ),
            (
                Some("application/x-protobuf"),
                Some(Protobuf),
                Some(Protobuf),
            ),
            (Some("image/png"), Some(png), Some(png)),
            (
                Some("image/jpeg"),
                Some(Image(ImageFormat::Jpeg)),
                Some(Image(ImageFormat::Jpeg)),
            ),
            (Some("text/csv"), None, None),
            (Some("text/plain"), None, None),
        ] {
            for (transport, expected) in [(Transport::Http, http), (Transport::Zenoh, zenoh)] {
                let got = FrameEncoding::of(transport, media);
                match expected {
                    Some(e) => assert_eq!(got.ok(), Some(e), "{media:?} on {transport:?}"),
                    None => assert_eq!(
                        got.map_err(|e| e.code()).err(),
                        Some(ErrorCode::UnsupportedMediaType),
                        "{media:?} on {transport:?}"
                    ),
                }
            }
        }
    }

    #[test]
    fn session_specs_decode_from_json_and_protobuf() {
        use prost::Message as _;
        let json = br#"{"id": "cam", "seed": 7}"#;
        for media in [None, Some("application/json")] {
            let spec = decode_session_spec(json, media).unwrap();
            assert_eq!((spec.id.as_deref(), spec.seed), (Some("cam"), Some(7)));
        }
        let config = pb::SessionConfig {
            id: "pb".into(),
            mode: pb::Mode::Occupancy as i32,
            config_json: String::new(),
            seed: 3,
        }
        .encode_to_vec();
        for media in ["application/protobuf", "application/x-protobuf"] {
            let spec = decode_session_spec(&config, Some(media)).unwrap();
            assert_eq!((spec.id.as_deref(), spec.seed), (Some("pb"), Some(3)));
        }
        for empty in [&b""[..], b" \n", b"null"] {
            assert_eq!(
                decode_session_spec(empty, None).unwrap(),
                SessionSpec::default()
            );
        }
        assert_eq!(
            decode_session_spec(b"  ", Some("text/csv")).unwrap(),
            SessionSpec::default()
        );
        let code = |bytes: &[u8], media| decode_session_spec(bytes, media).unwrap_err().code();
        assert_eq!(code(b"[1]", None), ErrorCode::MalformedBody);
        assert_eq!(code(b"{", None), ErrorCode::MalformedBody);
        assert_eq!(
            code(&[0xff, 0xff], Some("application/protobuf")),
            ErrorCode::MalformedBody
        );
        assert_eq!(
            code(json, Some("text/csv")),
            ErrorCode::UnsupportedMediaType
        );
        assert_eq!(
            code(json, Some("image/png")),
            ErrorCode::UnsupportedMediaType
        );
        assert_eq!(
            code(json, Some("zenoh/bytes")),
            ErrorCode::UnsupportedMediaType
        );
    }

    #[test]
    fn frames_decode_from_every_encoding() {
        use prost::Message as _;
        let json = br#"{"sequence": 2, "detections": []}"#;
        assert_eq!(
            decode_frame(json, FrameEncoding::Json).unwrap().sequence,
            Some(2)
        );
        let pb_frame = pb::Frame {
            sequence: Some(3),
            payload: Some(pb::frame::Payload::Detections(pb::DetectionSet::default())),
            ..Default::default()
        };
        let frame = decode_frame(&pb_frame.encode_to_vec(), FrameEncoding::Protobuf).unwrap();
        assert_eq!(frame.sequence, Some(3));
        let image = decode_frame(b"png bytes", FrameEncoding::Image(ImageFormat::Png)).unwrap();
        assert_eq!((image.sequence, image.payload.kind()), (None, "image"));
        let code = |bytes: &[u8], encoding| decode_frame(bytes, encoding).unwrap_err().code();
        assert_eq!(code(b"{", FrameEncoding::Json), ErrorCode::MalformedFrame);
        assert_eq!(
            code(&[0xff, 0xff], FrameEncoding::Protobuf),
            ErrorCode::MalformedFrame
        );
        assert_eq!(
            code(
                &pb::Frame::default().encode_to_vec(),
                FrameEncoding::Protobuf
            ),
            ErrorCode::MissingPayload
        );
    }
}
