//! The Foxglove side (`--foxglove ADDR`, `[foxglove] listen`): a WebSocket server of the
//! official `foxglove` crate (subprotocol `foxglove.sdk.v1`) that shows every session live in
//! Foxglove (or a Lichtblick that speaks that subprotocol, see docs/SERVICE.md).
//!
//! Channels per session, named after the session's Zenoh keys
//! (`tracker/@v1/<platform>/sessions/<session>/…`), all protobuf:
//! - `…/out/annotations`: `foxglove.ImageAnnotations`, every processed frame: one line loop
//!   per track (the box, in image pixels) and one text (`<id> <class> <existence>`), both with
//!   the track's `id`, `class_id` and `existence_probability` as metadata.
//! - `…/out/tracks`: the `tracker.v1.TrackUpdate` that Zenoh publishes (the project's own
//!   schema, from `wire::pb::FILE_DESCRIPTOR_SET`).
//! - `…/out/uncertainty`: occupancy sessions' uncertainty map as a `foxglove.RawImage`
//!   (`mono8`, the map's width × height, which is the frame's for a camera image).
//! - `…/in/image`: the frame, when it is a PNG or JPEG image (a camera frame, or a grayscale
//!   probability map), as a `foxglove.CompressedImage` with the bytes that came in;
//!   `…/in/raw_image`: an `rgb8` raw frame as a `foxglove.RawImage`. Both are advertised at the
//!   session's first frame of that kind.
//!
//! Every message's log time and header timestamp is the frame's `timestamp_ns`; images and
//! annotations share the frame id `<session>`, so Foxglove's image panel lays them together.
//!
//! Nothing here blocks a worker: a channel with no subscribed client costs one atomic load
//! (nothing is built or encoded), and the server's `log` only queues the encoded message for
//! each client (a bounded queue per client; a client that falls behind loses its oldest
//! messages, it never holds a worker).

use std::net::SocketAddr;
use std::sync::{Arc, OnceLock};

use ::foxglove::bytes::Bytes;
use ::foxglove::messages::{
    points_annotation, Color, CompressedImage, ImageAnnotations, KeyValuePair, Point2,
    PointsAnnotation, RawImage, TextAnnotation, Timestamp,
};
use ::foxglove::{
    Channel, Context, FoxgloveError, PartialMetadata, RawChannel, Schema, WebSocketServer,
    WebSocketServerHandle,
};
use prost::Message;

use super::metrics::Metrics;
use super::registry::{Published, SessionSink, SessionStart, Sink};
use crate::wire::message::{self, Mode, Payload, Track, TrackUpdate, UncertaintyMap};
use crate::wire::{encoding, pb};

/// How long a shutdown waits for the clients' connections to close.
const STOP_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// A running Foxglove WebSocket server and the context its sessions' channels live in.
pub struct FoxgloveServer {
    /// One context per service (not the crate's global one), so two services in one process
    /// (the tests) never see each other's channels.
    context: Arc<Context>,
    handle: WebSocketServerHandle,
    prefix: String,
    addr: SocketAddr,
}

impl FoxgloveServer {
    /// Binds `addr` (port 0: any free port) and starts serving on the current tokio runtime.
    pub async fn start(addr: SocketAddr, platform: &str) -> Result<Self, FoxgloveError> {
        let context = Context::new();
        // The crate joins host and port as text: an IPv6 address needs its brackets.
        let host = match addr {
            SocketAddr::V4(a) => a.ip().to_string(),
            SocketAddr::V6(a) => format!("[{}]", a.ip()),
        };
        let handle = WebSocketServer::new()
            .name(format!("tracker {platform}"))
            .bind(host, addr.port())
            .context(&context)
            .start()
            .await?;
        let addr = SocketAddr::new(addr.ip(), handle.port());
        Ok(FoxgloveServer {
            context,
            handle,
            prefix: super::zenoh::prefix(platform),
            addr,
        })
    }

    /// The address it listens on (the real port when started on port 0).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The sink that gives every session its channels.
    pub fn sink(&self) -> Arc<dyn Sink> {
        Arc::new(FoxgloveSink {
            context: self.context.clone(),
            prefix: self.prefix.clone(),
        })
    }

    /// Closes every client connection and the listener.
    pub async fn stop(self) {
        let stopping = self.handle.stop();
        if tokio::time::timeout(STOP_TIMEOUT, stopping.wait())
            .await
            .is_err()
        {
            tracing::warn!("Foxglove clients still connected after {STOP_TIMEOUT:?}: dropped");
        }
    }
}

struct FoxgloveSink {
    context: Arc<Context>,
    prefix: String,
}

impl Sink for FoxgloveSink {
    fn open(&self, start: &SessionStart<'_>) -> Box<dyn SessionSink> {
        let base = format!("{}/sessions/{}", self.prefix, start.id);
        let ctx = &self.context;
        let tracks = ctx
            .channel_builder(format!("{base}/out/tracks"))
            .message_encoding("protobuf")
            .schema(Schema::new(
                encoding::TRACK_UPDATE_SCHEMA,
                "protobuf",
                pb::FILE_DESCRIPTOR_SET,
            ))
            .build_raw()
            .map_err(|e| tracing::error!(session = start.id, "Foxglove tracks channel: {e}"))
            .ok();
        Box::new(FoxgloveSessionSink {
            context: ctx.clone(),
            frame_id: start.id.to_string(),
            annotations: ctx
                .channel_builder(format!("{base}/out/annotations"))
                .build(),
            tracks,
            uncertainty: (start.mode == Mode::Occupancy).then(|| {
                ctx.channel_builder(format!("{base}/out/uncertainty"))
                    .build()
            }),
            image_topic: format!("{base}/in/image"),
            raw_image_topic: format!("{base}/in/raw_image"),
            image: OnceLock::new(),
            raw_image: OnceLock::new(),
        })
    }
}

/// One session's channels. Those of every frame are advertised when the session opens, so a
/// client can subscribe before its first frame; the image channels at the first image of
/// their kind (a session of boxes never shows an empty image topic).
struct FoxgloveSessionSink {
    context: Arc<Context>,
    frame_id: String,
    annotations: Channel<ImageAnnotations>,
    tracks: Option<Arc<RawChannel>>,
    /// Occupancy sessions only.
    uncertainty: Option<Channel<RawImage>>,
    image_topic: String,
    raw_image_topic: String,
    image: OnceLock<Channel<CompressedImage>>,
    raw_image: OnceLock<Channel<RawImage>>,
}

impl SessionSink for FoxgloveSessionSink {
    fn publish(&self, published: &Published, metrics: &Metrics) {
        let update = published.update.as_ref();
        let time_ns = update.timestamp_ns;
        let meta = PartialMetadata::with_log_time(time_ns);
        let stamp = timestamp(time_ns);
        if self.annotations.has_sinks() {
            self.annotations
                .log_with_meta(&annotations(update, stamp), meta);
            metrics.published("foxglove_annotations");
        }
        if let Some(tracks) = self.tracks.as_ref().filter(|c| c.has_sinks()) {
            tracks.log_with_meta(&pb::TrackUpdate::from(update).encode_to_vec(), meta);
            metrics.published("foxglove_tracks");
        }
        if let (Some(channel), Some(map)) = (&self.uncertainty, &published.uncertainty) {
            if channel.has_sinks() {
                channel.log_with_meta(&uncertainty_image(map, stamp, &self.frame_id), meta);
                metrics.published("foxglove_uncertainty");
            }
        }
        if let Some(frame) = &published.frame {
            self.publish_frame(frame, stamp, meta, metrics);
        }
    }

    fn close(&self) {
        self.close_channels();
    }
}

impl FoxgloveSessionSink {
    fn publish_frame(
        &self,
        frame: &message::Frame,
        stamp: Option<Timestamp>,
        meta: PartialMetadata,
        metrics: &Metrics,
    ) {
        match &frame.payload {
            Payload::Image(image) => {
                let channel = self.image.get_or_init(|| {
                    self.context
                        .channel_builder(self.image_topic.clone())
                        .build()
                });
                if channel.has_sinks() {
                    channel.log_with_meta(
                        &CompressedImage {
                            timestamp: stamp,
                            frame_id: self.frame_id.clone(),
                            data: Bytes::copy_from_slice(&image.data),
                            // Foxglove's names; the frame allows `jpg` and any case too.
                            format: if image.format.eq_ignore_ascii_case("png") {
                                "png".into()
                            } else {
                                "jpeg".into()
                            },
                        },
                        meta,
                    );
                    metrics.published("foxglove_image");
                }
            }
            Payload::RawImage(raw) if raw.encoding == "rgb8" => {
                let channel = self.raw_image.get_or_init(|| {
                    self.context
                        .channel_builder(self.raw_image_topic.clone())
                        .build()
                });
                if channel.has_sinks() {
                    let step = if raw.step == 0 {
                        raw.width.saturating_mul(3)
                    } else {
                        raw.step
                    };
                    channel.log_with_meta(
                        &RawImage {
                            timestamp: stamp,
                            frame_id: self.frame_id.clone(),
                            width: raw.width,
                            height: raw.height,
                            encoding: raw.encoding.clone(),
                            step,
                            data: Bytes::copy_from_slice(&raw.data),
                        },
                        meta,
                    );
                    metrics.published("foxglove_image");
                }
            }
            _ => {}
        }
    }

    fn close_channels(&self) {
        self.annotations.close();
        if let Some(c) = &self.tracks {
            c.close();
        }
        if let Some(c) = &self.uncertainty {
            c.close();
        }
        if let Some(c) = self.image.get() {
            c.close();
        }
        if let Some(c) = self.raw_image.get() {
            c.close();
        }
    }
}

impl Drop for FoxgloveSessionSink {
    /// A sink dropped without `close` takes its channels with it too (closing twice is a
    /// no-op), so no client keeps seeing a session that is gone.
    fn drop(&mut self) {
        self.close_channels();
    }
}

/// A frame timestamp as Foxglove's (seconds and nanoseconds since the epoch); `None` past
/// 2106, where its `u32` seconds end.
fn timestamp(ns: u64) -> Option<Timestamp> {
    let sec = u32::try_from(ns / 1_000_000_000).ok()?;
    Timestamp::new_checked(sec, (ns % 1_000_000_000) as u32)
}

/// A distinct, stable colour per track id (hues a golden angle apart).
fn track_color(id: u64) -> Color {
    let hue = (id as f64 * 0.618_033_988_749_895).fract() * 6.0;
    let x = 1.0 - (hue % 2.0 - 1.0).abs();
    let (r, g, b) = match hue as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    Color { r, g, b, a: 1.0 }
}

/// A track's identity as annotation metadata. Floats are written in Rust's shortest exact
/// form, so a client reads back the value `GET /v1/sessions/{id}/tracks` shows.
fn track_metadata(track: &Track) -> Vec<KeyValuePair> {
    let pair = |key: &str, value: String| KeyValuePair {
        key: key.into(),
        value,
    };
    vec![
        pair("id", track.id.to_string()),
        pair("class_id", track.class_id.clone()),
        pair(
            "existence_probability",
            track.existence_probability.to_string(),
        ),
    ]
}

/// The boxes of one update, in image pixels: a line loop (top-left, top-right, bottom-right,
/// bottom-left) and a label above its top-left corner per track.
fn annotations(update: &TrackUpdate, stamp: Option<Timestamp>) -> ImageAnnotations {
    let mut points = Vec::with_capacity(update.tracks.len());
    let mut texts = Vec::with_capacity(update.tracks.len());
    for track in &update.tracks {
        let b = &track.bbox;
        let (x0, y0) = (b.center_x - b.size_x / 2.0, b.center_y - b.size_y / 2.0);
        let (x1, y1) = (b.center_x + b.size_x / 2.0, b.center_y + b.size_y / 2.0);
        let color = track_color(track.id);
        let metadata = track_metadata(track);
        points.push(PointsAnnotation {
            timestamp: stamp,
            r#type: points_annotation::Type::LineLoop as i32,
            points: [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
                .map(|(x, y)| Point2 { x, y })
                .to_vec(),
            outline_color: Some(color),
            outline_colors: Vec::new(),
            fill_color: None,
            thickness: 2.0,
            metadata: metadata.clone(),
        });
        texts.push(TextAnnotation {
            timestamp: stamp,
            position: Some(Point2 { x: x0, y: y0 }),
            text: format!(
                "{} {} {:.2}",
                track.id, track.class_id, track.existence_probability
            ),
            font_size: 12.0,
            text_color: Some(color),
            background_color: Some(Color {
                r: 0.0,
                g: 0.0,
                b: 0.0,
                a: 0.6,
            }),
            metadata,
        });
    }
    ImageAnnotations {
        timestamp: stamp,
        circles: Vec::new(),
        points,
        texts,
        metadata: vec![
            KeyValuePair {
                key: "session".into(),
                value: update.session.clone(),
            },
            KeyValuePair {
                key: "sequence".into(),
                value: update.sequence.to_string(),
            },
        ],
    }
}

/// The uncertainty map as an 8-bit image (0 = certain, 255 = u of 1).
fn uncertainty_image(map: &UncertaintyMap, stamp: Option<Timestamp>, frame_id: &str) -> RawImage {
    RawImage {
        timestamp: stamp,
        frame_id: frame_id.to_string(),
        width: map.width,
        height: map.height,
        encoding: "mono8".into(),
        step: map.width,
        data: Bytes::copy_from_slice(&map.u8),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::message::BoundingBox2D;

    #[test]
    fn timestamps_split_into_seconds_and_nanoseconds() {
        let t = timestamp(1_700_000_000_123_456_789).unwrap();
        assert_eq!((t.sec(), t.nsec()), (1_700_000_000, 123_456_789));
        assert!(timestamp(u64::MAX).is_none());
    }

    #[test]
    fn a_track_becomes_a_box_and_a_label_with_its_identity() {
        let update = TrackUpdate {
            session: "s".into(),
            sequence: 3,
            timestamp_ns: 5,
            mode: Mode::Particle,
            tracks: vec![Track {
                id: 7,
                object_id: String::new(),
                class_id: "car".into(),
                bbox: BoundingBox2D {
                    center_x: 10.0,
                    center_y: 20.0,
                    size_x: 4.0,
                    size_y: 6.0,
                },
                covariance: Vec::new(),
                velocity_x: 0.0,
                velocity_y: 0.0,
                existence_probability: 0.1 + 0.2,
                age_frames: 1,
            }],
        };
        let a = annotations(&update, timestamp(5));
        let corners: Vec<_> = a.points[0].points.iter().map(|p| (p.x, p.y)).collect();
        assert_eq!(
            corners,
            [(8.0, 17.0), (12.0, 17.0), (12.0, 23.0), (8.0, 23.0)]
        );
        let p: f64 = a.points[0].metadata[2].value.parse().unwrap();
        assert_eq!(p, 0.1 + 0.2);
        assert_eq!(a.texts[0].text, "7 car 0.30");
        assert_ne!(track_color(1), track_color(2));
    }
}
