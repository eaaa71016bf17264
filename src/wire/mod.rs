//! Messages on the wire: `Frame`, `TrackUpdate`, `UncertaintyMap` and session configuration,
//! as protobuf (from `proto/tracker/v1/tracker.proto`) and as JSON.
//!
//! Boundary: the only module that knows protobuf and JSON encodings. The transports (HTTP,
//! Zenoh) hand it bytes and a media type and get typed messages back.
//! - [`pb`]: the prost types generated from `proto/`.
//! - [`message`]: the same messages as serde types (the JSON bodies of HTTP and of JSON samples
//!   on Zenoh), with OpenAPI schemas.
//! - [`decode`]: media types → encodings, the one decoder of frames (HTTP bodies and Zenoh
//!   samples) and of session specs.
//! - [`convert`]: protobuf ↔ JSON types, and JSON types ↔ validated core inputs and outputs.
//!   The core never sees either encoding.
//! - [`error`]: [`ErrorCode`](error::ErrorCode), the stable codes of error bodies and drop
//!   reasons.

pub mod convert;
pub mod decode;
pub mod error;
pub mod message;

/// Generated from `proto/tracker/v1/tracker.proto` by `build.rs`.
#[allow(clippy::all, missing_docs)]
pub mod pb {
    include!(concat!(env!("OUT_DIR"), "/tracker.v1.rs"));

    /// The encoded `google.protobuf.FileDescriptorSet` of `tracker.proto`: what a reader
    /// needs to decode these messages without this crate (MCAP schemas, Foxglove channels).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/tracker_descriptor_set.bin"));
}

/// Encodings of Zenoh samples and HTTP bodies.
pub mod encoding {
    pub const JSON: &str = "application/json";
    pub const PROTOBUF: &str = "application/protobuf";
    pub const PNG: &str = "image/png";
    pub const JPEG: &str = "image/jpeg";
    /// Schema names set on protobuf samples (`application/protobuf;<schema>`).
    pub const FRAME_SCHEMA: &str = "tracker.v1.Frame";
    pub const TRACK_UPDATE_SCHEMA: &str = "tracker.v1.TrackUpdate";
    pub const UNCERTAINTY_SCHEMA: &str = "tracker.v1.UncertaintyMap";
    pub const STREAM_SCHEMA: &str = "tracker.v1.StreamMessage";
}
