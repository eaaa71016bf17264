//! The error codes of the API: the `code` of every error body
//! (`{"error": {"code", "message"}}`), the drop reasons of the metrics
//! (`tracker_frames_dropped_total{reason}`) and of the logs.
//!
//! A code is part of the wire contract, so it is a wire type: one enum, one table below that
//! gives each variant its string ([`ErrorCode::as_str`]; serde and the OpenAPI schema write the
//! variant in snake_case, which a test keeps equal to it), and [`ErrorCode::ALL`] for the tests
//! that walk every code. The HTTP status of each
//! code is the service's business (`service::http::status_of`, an exhaustive match).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Declares [`ErrorCode`] from one table of `Variant => "string"`, so the enum, its strings and
/// [`ErrorCode::ALL`] cannot drift apart.
macro_rules! error_codes {
    ($($(#[doc = $doc:literal])* $variant:ident => $code:literal,)*) => {
        /// Stable, machine-readable name of an error (snake_case): the `code` of an error body
        /// and the `reason` label of a dropped frame.
        #[derive(
            Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize,
            ToSchema,
        )]
        #[serde(rename_all = "snake_case")]
        pub enum ErrorCode {
            $($(#[doc = $doc])* $variant,)*
        }

        impl ErrorCode {
            /// Every code, in the order of the table.
            pub const ALL: &'static [ErrorCode] = &[$(ErrorCode::$variant,)*];

            /// The code as it appears in error bodies and metric labels.
            pub const fn as_str(self) -> &'static str {
                match self {
                    $(ErrorCode::$variant => $code,)*
                }
            }
        }
    };
}

error_codes! {
    // Malformed requests (HTTP 400).
    /// A frame's bytes do not decode (JSON, protobuf) or break the schema.
    MalformedFrame => "malformed_frame",
    /// A request body other than a frame (a session spec) does not decode or cannot be read.
    MalformedBody => "malformed_body",
    /// A protobuf frame without any payload.
    MissingPayload => "missing_payload",
    /// A session id outside the allowed characters or length.
    InvalidSessionId => "invalid_session_id",
    /// A query string that does not parse.
    BadQuery => "bad_query",
    /// A header that does not parse (`Last-Event-ID`).
    BadHeader => "bad_header",
    // Nothing there (404, 405).
    /// No session of that id.
    UnknownSession => "unknown_session",
    /// No such route.
    NotFound => "not_found",
    /// The route does not take that method.
    MethodNotAllowed => "method_not_allowed",
    /// `DELETE …/recording` for a session that is not being recorded.
    NotRecording => "not_recording",
    // Conflicts (409).
    /// A late or repeated sequence number.
    SequenceConflict => "sequence_conflict",
    /// A session of that id exists already.
    SessionExists => "session_exists",
    /// `POST …/recording` for a session that is being recorded already.
    RecordingActive => "recording_active",
    /// `POST …/recording` on a service without a record folder (`--record`, `[record] dir`).
    RecordingUnavailable => "recording_unavailable",
    // Too large (413).
    /// A body or sample above `limits.max_frame_bytes`.
    PayloadTooLarge => "payload_too_large",
    /// An image above `limits.max_image_pixels`.
    ImageTooLarge => "image_too_large",
    // Unsupported encodings (415).
    /// A content type or Zenoh encoding that no frame (or session spec) is sent in.
    UnsupportedMediaType => "unsupported_media_type",
    /// An image format the session cannot read.
    UnsupportedImage => "unsupported_image",
    // Well-formed but refused frames and settings (422).
    /// A box that is not finite, negative, or has a malformed covariance.
    InvalidDetection => "invalid_detection",
    /// An occupancy map of the wrong size or with probabilities outside [0, 1].
    InvalidMap => "invalid_map",
    /// Image bytes that do not decode, or a raw image whose size, step or encoding is wrong.
    InvalidImage => "invalid_image",
    /// A payload the session's mode does not take.
    WrongPayload => "wrong_payload",
    /// A frame that names another session than the one it was sent to.
    SessionMismatch => "session_mismatch",
    /// A camera frame for a session whose detector cannot run.
    NoDetector => "no_detector",
    /// More boxes in one pass than `limits.max_detections`.
    TooManyDetections => "too_many_detections",
    /// More Monte-Carlo passes than `limits.max_samples`.
    TooManySamples => "too_many_samples",
    /// More classes than `limits.max_classes`.
    TooManyClasses => "too_many_classes",
    /// A timestamp not after the session's last one.
    TimestampNotIncreasing => "timestamp_not_increasing",
    /// An occupancy map of another size than the session's first.
    MapSizeChanged => "map_size_changed",
    /// Session settings the tracker config rejects.
    InvalidConfig => "invalid_config",
    /// A session snapshot that is damaged, truncated, of another session, or does not fit
    /// this service's settings.
    InvalidSnapshot => "invalid_snapshot",
    /// A session snapshot in a format version this build does not read.
    SnapshotVersion => "snapshot_version",
    // Protocol (426).
    /// `GET .../stream` without a WebSocket handshake.
    UpgradeRequired => "upgrade_required",
    // Load (429).
    /// The session's queue is full (`queue_policy = "reject"`).
    QueueFull => "queue_full",
    /// A newer frame pushed this one out of the queue (`latest_wins`).
    QueueOverflow => "queue_overflow",
    /// The service holds `sessions.max_sessions` sessions.
    SessionLimit => "session_limit",
    // The service's side (500, 503).
    /// A bug: a task of the service failed.
    Internal => "internal",
    /// A recording's file cannot be created (the record folder is not writable, full, …).
    RecordingFailed => "recording_failed",
    /// The service is shutting down.
    Draining => "draining",
    /// The frame was not processed in time (`wait=true`); it stays queued.
    Timeout => "timeout",
    /// The session was closed before the frame was processed.
    SessionClosed => "session_closed",
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A code equals its string (tests compare codes with the strings clients see).
impl PartialEq<&str> for ErrorCode {
    fn eq(&self, other: &&str) -> bool {
        self.as_str() == *other
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_are_unique_snake_case_and_serde_writes_as_str() {
        let mut seen = std::collections::BTreeSet::new();
        for &code in ErrorCode::ALL {
            let s = code.as_str();
            assert!(seen.insert(s), "{s} twice");
            assert!(
                !s.is_empty()
                    && s.split('_').all(|w| !w.is_empty()
                        && w.bytes()
                            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit())),
                "{s} is not snake_case"
            );
            assert_eq!(serde_json::to_value(code).unwrap(), s);
            assert_eq!(serde_json::from_value::<ErrorCode>(s.into()).unwrap(), code);
            assert_eq!(code.to_string(), s);
        }
        assert_eq!(seen.len(), ErrorCode::ALL.len());
    }
}
