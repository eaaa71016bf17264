//! The service's counters, rendered as Prometheus text on `/metrics`.
//!
//! Accounting invariant: every frame that reaches the service (HTTP request to a frames route,
//! Zenoh sample on a frames key) is counted once in `tracker_frames_received_total` and ends in
//! exactly one of `tracker_frames_processed_total` or `tracker_frames_dropped_total{reason}`;
//! until then it is in `tracker_queued_frames`. So received = processed + dropped + queued.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Duration;

/// Where a frame came in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Transport {
    Http,
    Zenoh,
}

impl Transport {
    pub fn as_str(self) -> &'static str {
        match self {
            Transport::Http => "http",
            Transport::Zenoh => "zenoh",
        }
    }
}

/// Upper bounds of the processing-time histogram, seconds.
const STEP_BUCKETS_S: [f64; 12] = [
    1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 1e-1,
];

/// Upper bounds of the frame-age histogram (arrival to publication), seconds.
const AGE_BUCKETS_S: [f64; 12] = [
    1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 1e-1, 2.5e-1, 1.0,
];

/// The `# HELP` and `# TYPE` lines of a metric.
fn block(text: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(text, "# HELP {name} {help}\n# TYPE {name} {kind}");
}

/// A Prometheus histogram of durations with fixed bounds.
#[derive(Debug)]
struct Histogram<const N: usize> {
    buckets: [AtomicU64; N],
    count: AtomicU64,
    sum_ns: AtomicU64,
}

impl<const N: usize> Default for Histogram<N> {
    fn default() -> Self {
        Histogram {
            buckets: std::array::from_fn(|_| AtomicU64::new(0)),
            count: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
        }
    }
}

impl<const N: usize> Histogram<N> {
    fn observe(&self, bounds: &[f64; N], took: Duration) {
        let s = took.as_secs_f64();
        for (bound, count) in bounds.iter().zip(&self.buckets) {
            if s <= *bound {
                count.fetch_add(1, Ordering::Relaxed);
            }
        }
        self.count.fetch_add(1, Ordering::Relaxed);
        self.sum_ns.fetch_add(
            u64::try_from(took.as_nanos()).unwrap_or(u64::MAX),
            Ordering::Relaxed,
        );
    }

    fn render(&self, text: &mut String, bounds: &[f64; N], name: &str, help: &str) {
        block(text, name, "histogram", help);
        for (bound, count) in bounds.iter().zip(&self.buckets) {
            let _ = writeln!(
                text,
                "{name}_bucket{{le=\"{bound}\"}} {}",
                count.load(Ordering::Relaxed)
            );
        }
        let count = self.count.load(Ordering::Relaxed);
        let _ = writeln!(
            text,
            "{name}_bucket{{le=\"+Inf\"}} {count}\n{name}_sum {}\n{name}_count {count}",
            self.sum_ns.load(Ordering::Relaxed) as f64 / 1e9
        );
    }
}

#[derive(Debug, Default)]
pub struct Metrics {
    received: [AtomicU64; 2],
    processed: AtomicU64,
    dropped: Mutex<BTreeMap<(Transport, &'static str), u64>>,
    skipped_boxes: AtomicU64,
    published: Mutex<BTreeMap<&'static str, u64>>,
    publish_errors: AtomicU64,
    sessions_created: AtomicU64,
    sessions_closed: Mutex<BTreeMap<&'static str, u64>>,
    steps: Histogram<{ STEP_BUCKETS_S.len() }>,
    ages: Histogram<{ AGE_BUCKETS_S.len() }>,
}

/// Figures of the moment that the counters do not hold.
#[derive(Clone, Copy, Debug, Default)]
pub struct Gauges {
    pub sessions: u64,
    pub queued_frames: u64,
    pub ready: bool,
}

impl Metrics {
    pub fn received(&self, transport: Transport) {
        self.received[transport as usize].fetch_add(1, Ordering::Relaxed);
    }

    pub fn dropped(&self, transport: Transport, reason: &'static str) {
        let mut d = self.dropped.lock().unwrap_or_else(|e| e.into_inner());
        *d.entry((transport, reason)).or_default() += 1;
    }

    pub fn processed(&self, took: Duration, skipped_boxes: usize) {
        self.processed.fetch_add(1, Ordering::Relaxed);
        self.skipped_boxes
            .fetch_add(skipped_boxes as u64, Ordering::Relaxed);
        self.steps.observe(&STEP_BUCKETS_S, took);
    }

    /// A processed frame's age when its update was published.
    pub fn published_age(&self, age: Duration) {
        self.ages.observe(&AGE_BUCKETS_S, age);
    }

    pub fn published(&self, channel: &'static str) {
        let mut p = self.published.lock().unwrap_or_else(|e| e.into_inner());
        *p.entry(channel).or_default() += 1;
    }

    pub fn publish_error(&self) {
        self.publish_errors.fetch_add(1, Ordering::Relaxed);
    }

    pub fn session_created(&self) {
        self.sessions_created.fetch_add(1, Ordering::Relaxed);
    }

    pub fn session_closed(&self, reason: &'static str) {
        let mut c = self
            .sessions_closed
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        *c.entry(reason).or_default() += 1;
    }

    /// Total frames received, processed and dropped (all transports).
    pub fn totals(&self) -> (u64, u64, u64) {
        let received = self
            .received
            .iter()
            .map(|c| c.load(Ordering::Relaxed))
            .sum();
        let dropped = self
            .dropped
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .values()
            .sum();
        (received, self.processed.load(Ordering::Relaxed), dropped)
    }

    /// Drops of one reason, all transports.
    pub fn dropped_for(&self, reason: &str) -> u64 {
        self.dropped
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
            .filter(|((_, r), _)| *r == reason)
            .map(|(_, n)| n)
            .sum()
    }

    /// The Prometheus text exposition.
    pub fn render(&self, gauges: Gauges) -> String {
        let mut text = String::new();
        block(
            &mut text,
            "tracker_frames_received_total",
            "counter",
            "Frames that reached the service.",
        );
        for t in [Transport::Http, Transport::Zenoh] {
            let _ = writeln!(
                text,
                "tracker_frames_received_total{{transport=\"{}\"}} {}",
                t.as_str(),
                self.received[t as usize].load(Ordering::Relaxed)
            );
        }
        block(
            &mut text,
            "tracker_frames_processed_total",
            "counter",
            "Frames the trackers processed.",
        );
        let _ = writeln!(
            text,
            "tracker_frames_processed_total {}",
            self.processed.load(Ordering::Relaxed)
        );
        block(
            &mut text,
            "tracker_frames_dropped_total",
            "counter",
            "Frames dropped, by transport and reason (the error code).",
        );
        for ((t, reason), n) in self
            .dropped
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
        {
            let _ = writeln!(
                text,
                "tracker_frames_dropped_total{{transport=\"{}\",reason=\"{reason}\"}} {n}",
                t.as_str()
            );
        }
        block(
            &mut text,
            "tracker_queued_frames",
            "gauge",
            "Frames waiting in session queues.",
        );
        let _ = writeln!(text, "tracker_queued_frames {}", gauges.queued_frames);
        block(
            &mut text,
            "tracker_boxes_skipped_total",
            "counter",
            "Detections left out for having zero width or height.",
        );
        let _ = writeln!(
            text,
            "tracker_boxes_skipped_total{{reason=\"zero_area\"}} {}",
            self.skipped_boxes.load(Ordering::Relaxed)
        );
        block(
            &mut text,
            "tracker_published_total",
            "counter",
            "Messages published, by channel.",
        );
        for (channel, n) in self
            .published
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
        {
            let _ = writeln!(text, "tracker_published_total{{channel=\"{channel}\"}} {n}");
        }
        block(
            &mut text,
            "tracker_publish_errors_total",
            "counter",
            "Zenoh puts that failed.",
        );
        let _ = writeln!(
            text,
            "tracker_publish_errors_total {}",
            self.publish_errors.load(Ordering::Relaxed)
        );
        block(&mut text, "tracker_sessions", "gauge", "Open sessions.");
        let _ = writeln!(text, "tracker_sessions {}", gauges.sessions);
        block(
            &mut text,
            "tracker_sessions_created_total",
            "counter",
            "Sessions created.",
        );
        let _ = writeln!(
            text,
            "tracker_sessions_created_total {}",
            self.sessions_created.load(Ordering::Relaxed)
        );
        block(
            &mut text,
            "tracker_sessions_closed_total",
            "counter",
            "Sessions closed, by reason.",
        );
        for (reason, n) in self
            .sessions_closed
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .iter()
        {
            let _ = writeln!(
                text,
                "tracker_sessions_closed_total{{reason=\"{reason}\"}} {n}"
            );
        }
        self.steps.render(
            &mut text,
            &STEP_BUCKETS_S,
            "tracker_frame_processing_seconds",
            "Tracker time per frame.",
        );
        self.ages.render(
            &mut text,
            &AGE_BUCKETS_S,
            "tracker_frame_age_seconds",
            "Time from a processed frame's arrival to the publication of its update (queue wait, decoding, detector, tracker, publication).",
        );
        block(
            &mut text,
            "tracker_ready",
            "gauge",
            "1 when the service takes frames.",
        );
        let _ = writeln!(text, "tracker_ready {}", u8::from(gauges.ready));
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_render_as_prometheus_text() {
        let m = Metrics::default();
        m.received(Transport::Zenoh);
        m.received(Transport::Zenoh);
        m.received(Transport::Http);
        m.dropped(Transport::Zenoh, "malformed_frame");
        m.processed(Duration::from_micros(30), 2);
        let text = m.render(Gauges {
            sessions: 1,
            queued_frames: 1,
            ready: true,
        });
        for line in [
            "tracker_frames_received_total{transport=\"zenoh\"} 2",
            "tracker_frames_dropped_total{transport=\"zenoh\",reason=\"malformed_frame\"} 1",
            "tracker_frames_processed_total 1",
            "tracker_boxes_skipped_total{reason=\"zero_area\"} 2",
            "tracker_frame_processing_seconds_bucket{le=\"0.00005\"} 1",
            "tracker_frame_processing_seconds_bucket{le=\"0.000025\"} 0",
            "tracker_queued_frames 1",
        ] {
            assert!(text.contains(line), "{line} missing from\n{text}");
        }
        assert_eq!(m.totals(), (3, 1, 1));
    }
}
