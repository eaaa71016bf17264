//! The service's counters, in a `prometheus-client` registry of its own (no global recorder, so
//! several services in one process, as in the tests, keep separate books), encoded on
//! `/metrics` as OpenMetrics text.
//!
//! Accounting invariant: every frame that reaches the service (HTTP request to a frames route,
//! Zenoh sample on a frames key) is counted once in `tracker_frames_received_total` and ends in
//! exactly one of `tracker_frames_processed_total` or `tracker_frames_dropped_total{reason}`;
//! until then it is in `tracker_queued_frames`. So received = processed + dropped + queued.

use std::sync::Mutex;
use std::time::Duration;

use prometheus_client::encoding::{EncodeLabelSet, EncodeLabelValue, LabelValueEncoder};
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;

use crate::wire::error::ErrorCode;

pub use crate::wire::decode::Transport;

/// The `Content-Type` of [`Metrics::render`]'s text.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

/// Upper bounds of the processing-time histogram, seconds.
const STEP_BUCKETS_S: [f64; 12] = [
    1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 1e-1,
];

/// Upper bounds of the frame-age histogram (arrival to publication), seconds.
const AGE_BUCKETS_S: [f64; 12] = [
    1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 1e-1, 2.5e-1, 1.0,
];

impl EncodeLabelValue for Transport {
    fn encode(&self, encoder: &mut LabelValueEncoder) -> std::fmt::Result {
        std::fmt::Write::write_str(encoder, self.as_str())
    }
}

impl EncodeLabelValue for ErrorCode {
    fn encode(&self, encoder: &mut LabelValueEncoder) -> std::fmt::Result {
        std::fmt::Write::write_str(encoder, self.as_str())
    }
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct TransportLabel {
    transport: Transport,
}

/// A dropped frame's labels: its transport and the error code that dropped it.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct DropLabels {
    transport: Transport,
    reason: ErrorCode,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ReasonLabel {
    reason: &'static str,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ChannelLabel {
    channel: &'static str,
}

/// The service's metrics. Counters and histograms are the registry's (clones share their
/// values); the gauges are figures of the moment, set from [`Gauges`] when the text is encoded.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    /// `received` by transport, indexed by `Transport as usize` (both always shown).
    received: [Counter; 2],
    processed: Counter,
    dropped: Family<DropLabels, Counter>,
    skipped_zero_area: Counter,
    published: Family<ChannelLabel, Counter>,
    publish_errors: Counter,
    sessions_created: Counter,
    sessions_closed: Family<ReasonLabel, Counter>,
    steps: Histogram,
    ages: Histogram,
    missing: Family<TransportLabel, Counter>,
    snapshots_written: Counter,
    snapshot_bytes: Counter,
    snapshot_writes: Histogram,
    snapshots_failed: Counter,
    snapshots_superseded: Counter,
    snapshots_rejected: Family<ReasonLabel, Counter>,
    snapshots_restored: Counter,
    queued_frames: Gauge,
    sessions: Gauge,
    ready: Gauge,
    /// Held while the gauges are set and the text encoded, so concurrent scrapes each show
    /// their own figures.
    render: Mutex<()>,
}

/// Figures of the moment that the counters do not hold.
#[derive(Clone, Copy, Debug, Default)]
pub struct Gauges {
    pub sessions: u64,
    pub queued_frames: u64,
    pub ready: bool,
}

impl Default for Metrics {
    /// Every metric at zero, registered in the order `/metrics` lists them. Counters are
    /// registered without their `_total`, which the encoder appends.
    fn default() -> Self {
        let mut registry = Registry::default();
        let received = Family::<TransportLabel, Counter>::default();
        registry.register(
            "tracker_frames_received",
            "Frames that reached the service",
            received.clone(),
        );
        let processed = Counter::default();
        registry.register(
            "tracker_frames_processed",
            "Frames the trackers processed",
            processed.clone(),
        );
        let dropped = Family::<DropLabels, Counter>::default();
        registry.register(
            "tracker_frames_dropped",
            "Frames dropped, by transport and reason (the error code)",
            dropped.clone(),
        );
        let queued_frames = Gauge::default();
        registry.register(
            "tracker_queued_frames",
            "Frames waiting in session queues",
            queued_frames.clone(),
        );
        let skipped = Family::<ReasonLabel, Counter>::default();
        registry.register(
            "tracker_boxes_skipped",
            "Detections left out for having zero width or height",
            skipped.clone(),
        );
        let published = Family::<ChannelLabel, Counter>::default();
        registry.register(
            "tracker_published",
            "Messages published, by channel",
            published.clone(),
        );
        let publish_errors = Counter::default();
        registry.register(
            "tracker_publish_errors",
            "Zenoh puts that failed",
            publish_errors.clone(),
        );
        let sessions = Gauge::default();
        registry.register("tracker_sessions", "Open sessions", sessions.clone());
        let sessions_created = Counter::default();
        registry.register(
            "tracker_sessions_created",
            "Sessions created",
            sessions_created.clone(),
        );
        let sessions_closed = Family::<ReasonLabel, Counter>::default();
        registry.register(
            "tracker_sessions_closed",
            "Sessions closed, by reason",
            sessions_closed.clone(),
        );
        let steps = Histogram::new(STEP_BUCKETS_S);
        registry.register(
            "tracker_frame_processing_seconds",
            "Tracker time per frame",
            steps.clone(),
        );
        let ages = Histogram::new(AGE_BUCKETS_S);
        registry.register(
            "tracker_frame_age_seconds",
            "Time from a processed frame's arrival to the publication of its update (queue wait, decoding, detector, tracker, publication)",
            ages.clone(),
        );
        let missing = Family::<TransportLabel, Counter>::default();
        registry.register(
            "tracker_frames_missing",
            "Frames that never reached the service: sequence numbers a session's frames skipped (not counted in received)",
            missing.clone(),
        );
        let snapshots_written = Counter::default();
        registry.register(
            "tracker_snapshots_written",
            "Session snapshots written to the state store",
            snapshots_written.clone(),
        );
        let snapshot_bytes = Counter::default();
        registry.register(
            "tracker_snapshot_bytes_written",
            "Bytes of the session snapshots written",
            snapshot_bytes.clone(),
        );
        let snapshot_writes = Histogram::new(AGE_BUCKETS_S);
        registry.register(
            "tracker_snapshot_write_seconds",
            "Time to encode and durably write one snapshot (on the writer thread, off the frame path)",
            snapshot_writes.clone(),
        );
        let snapshots_failed = Counter::default();
        registry.register(
            "tracker_snapshot_failures",
            "Snapshot writes or removals that failed (logged)",
            snapshots_failed.clone(),
        );
        let snapshots_superseded = Counter::default();
        registry.register(
            "tracker_snapshots_superseded",
            "Snapshots replaced by a newer one of the same session before the writer got to them (the disk is not keeping up)",
            snapshots_superseded.clone(),
        );
        let snapshots_rejected = Family::<ReasonLabel, Counter>::default();
        registry.register(
            "tracker_snapshots_rejected",
            "Stored snapshots that could not be restored (moved aside), by reason",
            snapshots_rejected.clone(),
        );
        let snapshots_restored = Counter::default();
        registry.register(
            "tracker_snapshots_restored",
            "Sessions restored from a snapshot (at start or by PUT)",
            snapshots_restored.clone(),
        );
        let ready = Gauge::default();
        registry.register(
            "tracker_ready",
            "1 when the service takes frames",
            ready.clone(),
        );
        let transport = |transport| received.get_or_create_owned(&TransportLabel { transport });
        Metrics {
            received: [transport(Transport::Http), transport(Transport::Zenoh)],
            processed,
            dropped,
            skipped_zero_area: skipped.get_or_create_owned(&ReasonLabel {
                reason: "zero_area",
            }),
            published,
            publish_errors,
            sessions_created,
            sessions_closed,
            steps,
            ages,
            missing,
            snapshots_written,
            snapshot_bytes,
            snapshot_writes,
            snapshots_failed,
            snapshots_superseded,
            snapshots_rejected,
            snapshots_restored,
            queued_frames,
            sessions,
            ready,
            registry,
            render: Mutex::new(()),
        }
    }
}

impl Metrics {
    pub fn received(&self, transport: Transport) {
        self.received[transport as usize].inc();
    }

    /// A frame dropped for `reason`: every drop has an error code.
    pub fn dropped(&self, transport: Transport, reason: ErrorCode) {
        self.dropped
            .get_or_create(&DropLabels { transport, reason })
            .inc();
    }

    pub fn processed(&self, took: Duration, skipped_boxes: usize) {
        self.processed.inc();
        self.skipped_zero_area.inc_by(skipped_boxes as u64);
        self.steps.observe(took.as_secs_f64());
    }

    /// A processed frame's age when its update was published.
    pub fn published_age(&self, age: Duration) {
        self.ages.observe(age.as_secs_f64());
    }

    pub fn published(&self, channel: &'static str) {
        self.published
            .get_or_create(&ChannelLabel { channel })
            .inc();
    }

    pub fn publish_error(&self) {
        self.publish_errors.inc();
    }

    pub fn session_created(&self) {
        self.sessions_created.inc();
    }

    pub fn session_closed(&self, reason: &'static str) {
        self.sessions_closed
            .get_or_create(&ReasonLabel { reason })
            .inc();
    }

    /// `n` frames a session's sequence numbers skipped.
    pub fn missing(&self, transport: Transport, n: u64) {
        self.missing
            .get_or_create(&TransportLabel { transport })
            .inc_by(n);
    }

    pub fn snapshot_written(&self, bytes: usize, took: Duration) {
        self.snapshots_written.inc();
        self.snapshot_bytes.inc_by(bytes as u64);
        self.snapshot_writes.observe(took.as_secs_f64());
    }

    pub fn snapshot_failed(&self) {
        self.snapshots_failed.inc();
    }

    pub fn snapshot_superseded(&self) {
        self.snapshots_superseded.inc();
    }

    /// A stored snapshot that could not be restored; `reason` is an error code.
    pub fn snapshot_rejected(&self, reason: &'static str) {
        self.snapshots_rejected
            .get_or_create(&ReasonLabel { reason })
            .inc();
    }

    pub fn snapshot_restored(&self) {
        self.snapshots_restored.inc();
    }

    /// Total frames received, processed and dropped (all transports).
    pub fn totals(&self) -> (u64, u64, u64) {
        let received = self.received.iter().map(Counter::get).sum();
        let dropped = [Transport::Http, Transport::Zenoh]
            .into_iter()
            .flat_map(|transport| {
                ErrorCode::ALL
                    .iter()
                    .map(move |&reason| DropLabels { transport, reason })
            })
            .filter_map(|labels| self.dropped.get(&labels).map(|c| c.get()))
            .sum();
        (received, self.processed.get(), dropped)
    }

    /// The OpenMetrics text exposition ([`CONTENT_TYPE`]), with `gauges` as the figures of the
    /// moment.
    pub fn render(&self, gauges: Gauges) -> String {
        let _rendering = self.render.lock().unwrap_or_else(|e| e.into_inner());
        let whole = |n: u64| i64::try_from(n).unwrap_or(i64::MAX);
        self.sessions.set(whole(gauges.sessions));
        self.queued_frames.set(whole(gauges.queued_frames));
        self.ready.set(i64::from(gauges.ready));
        let mut text = String::new();
        if let Err(e) = prometheus_client::encoding::text::encode(&mut text, &self.registry) {
            // Only a label encoder can fail, and ours write plain strings.
            tracing::error!("encoding the metrics: {e}");
        }
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_render_as_openmetrics_text() {
        let m = Metrics::default();
        m.received(Transport::Zenoh);
        m.received(Transport::Zenoh);
        m.received(Transport::Http);
        m.dropped(Transport::Zenoh, ErrorCode::MalformedFrame);
        m.processed(Duration::from_micros(30), 2);
        m.published_age(Duration::from_millis(2));
        let text = m.render(Gauges {
            sessions: 1,
            queued_frames: 1,
            ready: true,
        });
        eprintln!("{text}");
        for line in [
            "tracker_frames_received_total{transport=\"zenoh\"} 2",
            "tracker_frames_received_total{transport=\"http\"} 1",
            "tracker_frames_dropped_total{transport=\"zenoh\",reason=\"malformed_frame\"} 1",
            "tracker_frames_processed_total 1",
            "tracker_boxes_skipped_total{reason=\"zero_area\"} 2",
            "tracker_frame_processing_seconds_bucket{le=\"0.00005\"} 1",
            "tracker_frame_processing_seconds_bucket{le=\"0.000025\"} 0",
            "tracker_frame_processing_seconds_count 1",
            "tracker_frame_age_seconds_bucket{le=\"0.0025\"} 1",
            "tracker_queued_frames 1",
            "tracker_sessions 1",
            "tracker_ready 1",
        ] {
            assert!(text.contains(line), "{line} missing from\n{text}");
        }
        assert!(text.ends_with("# EOF\n"));
        assert_eq!(m.totals(), (3, 1, 1));
    }
}
