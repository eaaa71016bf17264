//! Sessions: each owns its trackers, seed, queue and subscribers.
//!
//! Frames enter through [`Registry::submit`] (HTTP: checked in full and numbered at the door)
//! or [`Registry::submit_sample`] (Zenoh: queued as they came, checked and numbered at their
//! turn), then wait in their session's queue. A fixed set of worker threads ([`Workers`], not
//! the async runtime) takes the sessions with waiting frames in turn, one frame a turn, steps
//! the trackers and publishes the update: to the [`Sink`] (Zenoh), to the session's broadcast
//! (SSE, WebSocket) and to its history (MOT rows for export, recent updates for SSE
//! resumption).
//!
//! Queue policy: a session holds at most `queue_frames` waiting frames; with `latest_wins` a new
//! frame pushes out the oldest waiting one (dropped, reason `queue_overflow`), with `reject` the
//! new frame is refused (`queue_full`). Sequence numbers must increase strictly and timestamps
//! too; late and repeated frames are refused (`sequence_conflict`). A frame without a sequence
//! number gets the next one, a frame without a timestamp its arrival time.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock, RwLock};
use std::time::{Duration, Instant};

use thiserror::Error;
use tokio::sync::{broadcast, oneshot};

use super::config::{valid_name, QueuePolicy, ServiceSettings};
use super::metrics::{Gauges, Metrics, Transport};
use super::session::{settings_from_json, SettingsError};
pub use super::snapshot::MotRow;
use super::snapshot::{SessionCounters, SessionSnapshot, SnapshotError};
use super::store::{Snapshots, Written};
use crate::inference::boxes::{self, BoxDetector, BoxHead};
use crate::inference::occupancy::OccupancyNet;
use crate::pipeline::camera::Camera;
use crate::pipeline::{Pipeline, StateError, TrackerSettings};
use crate::wire::convert::{self, CheckedFrame, FrameContent, FrameError, FrameLimits};
use crate::wire::decode::{self, FrameEncoding};
use crate::wire::error::ErrorCode;
use crate::wire::message::{
    Frame, Mode, Payload, SessionInfo, SessionSpec, TrackUpdate, UncertaintyMap,
};

/// Why a session cannot be created or a frame cannot be taken. Each has a stable code.
#[derive(Debug, Error)]
pub enum ServiceError {
    #[error("no session \"{0}\"")]
    UnknownSession(String),
    #[error("session \"{0}\" already exists")]
    SessionExists(String),
    #[error("session id \"{0}\" must be 1-64 letters, digits, '_', '-' or '.', not only dots")]
    InvalidSessionId(String),
    #[error("the service holds its limit of {0} sessions")]
    SessionLimit(usize),
    #[error(transparent)]
    Settings(#[from] SettingsError),
    #[error(transparent)]
    Frame(#[from] FrameError),
    #[error(
        "sequence {got} is not after {last}, the session's last accepted frame (late or repeated)"
    )]
    SequenceConflict { got: u64, last: u64 },
    #[error("timestamp {got} ns is not after {last} ns, the session's last accepted frame")]
    Timestamp { got: u64, last: u64 },
    #[error("the session's queue holds its limit of {0} frames")]
    QueueFull(usize),
    #[error("a newer frame pushed this one out of the session's queue (latest wins)")]
    Overflowed,
    #[error("the tracker refused the frame: {0}")]
    Step(String, ErrorCode),
    #[error("the session was closed before the frame was processed")]
    SessionClosed,
    #[error("the service is shutting down")]
    Draining,
    #[error(transparent)]
    Snapshot(#[from] SnapshotError),
    #[error("the snapshot is of session \"{inside}\", not \"{path}\"")]
    SnapshotMismatch { path: String, inside: String },
    #[error("the snapshot does not fit this service's settings: {0}")]
    SnapshotState(String),
}

impl ServiceError {
    pub fn code(&self) -> ErrorCode {
        match self {
            ServiceError::UnknownSession(_) => ErrorCode::UnknownSession,
            ServiceError::SessionExists(_) => ErrorCode::SessionExists,
            ServiceError::InvalidSessionId(_) => ErrorCode::InvalidSessionId,
            ServiceError::SessionLimit(_) => ErrorCode::SessionLimit,
            ServiceError::Settings(_) => ErrorCode::InvalidConfig,
            ServiceError::Frame(e) => e.code(),
            ServiceError::SequenceConflict { .. } => ErrorCode::SequenceConflict,
            ServiceError::Timestamp { .. } => ErrorCode::TimestampNotIncreasing,
            ServiceError::QueueFull(_) => ErrorCode::QueueFull,
            ServiceError::Overflowed => ErrorCode::QueueOverflow,
            ServiceError::Step(_, code) => *code,
            ServiceError::SessionClosed => ErrorCode::SessionClosed,
            ServiceError::Draining => ErrorCode::Draining,
            ServiceError::Snapshot(SnapshotError::Version { .. }) => ErrorCode::SnapshotVersion,
            ServiceError::Snapshot(_)
            | ServiceError::SnapshotMismatch { .. }
            | ServiceError::SnapshotState(_) => ErrorCode::InvalidSnapshot,
        }
    }
}

/// Updates kept for SSE resumption (about 4 s at 30 frames/s).
pub const RESUME_FRAMES: usize = 128;

/// What one processed frame publishes.
#[derive(Debug)]
pub struct Published {
    pub update: Arc<TrackUpdate>,
    pub uncertainty: Option<Arc<UncertaintyMap>>,
    /// The frame as it went into the trackers, with its session, sequence number and
    /// timestamp filled in: kept for a camera image (the latest one is shown), and for every
    /// frame while a sink or tap of the session wants frames (recordings).
    pub frame: Option<Arc<Frame>>,
    /// When the frame reached the service.
    pub received_at: Instant,
}

/// Where a session's outputs start: what a sink or tap is told when it opens.
pub struct SessionStart<'a> {
    pub id: &'a str,
    pub mode: Mode,
    pub seed: u64,
    pub config: &'a serde_json::Map<String, serde_json::Value>,
    /// The session's state before its next frame, as snapshot bytes (`service::snapshot`),
    /// when it has processed frames already (restored, or a tap attached mid-session); `None`
    /// for a session that starts from nothing.
    pub resumed: Option<&'a [u8]>,
}

/// Where sessions publish besides their own subscribers (Zenoh; recordings with `--record`):
/// opened for every session when it is created or restored.
pub trait Sink: Send + Sync {
    /// Declares a session's outputs; dropping the result (or [`SessionSink::close`])
    /// undeclares them.
    fn open(&self, start: &SessionStart<'_>) -> Box<dyn SessionSink>;
    /// Whether its sessions' [`Published::frame`] must hold every input frame.
    fn wants_frames(&self) -> bool {
        false
    }
}

/// One session's outputs. `publish` runs on a worker thread, after the frame's update is
/// kept and before the next frame of the session starts (for a tap: while the session's
/// pipeline is locked): it must not block for long.
pub trait SessionSink: Send + Sync {
    fn publish(&self, published: &Published, metrics: &Metrics);
    /// The session closed (deleted, idle or shutdown): finish what is open.
    fn close(&self) {}
}

/// A sink attached to one running session ([`Session::attach`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct TapId(u64);

struct Tap {
    id: TapId,
    sink: Arc<dyn SessionSink>,
    wants_frames: bool,
}

/// A queued frame's content.
enum Work {
    /// Checked and numbered at the door (HTTP): ready for the trackers, with the frame's
    /// kept copy (see [`Published::frame`]).
    Ready(convert::FrameInput, Option<Arc<Frame>>),
    /// A Zenoh sample as it came: decoded, checked and numbered when its turn comes, so a
    /// flood is shed (latest wins) before anything is spent on decoding it.
    Sample {
        bytes: Vec<u8>,
        encoding: FrameEncoding,
    },
}

struct Pending {
    work: Work,
    arrival: Arrival,
}

/// Whether a frame is an image to show: compressed (PNG or JPEG: a camera frame, or a
/// grayscale probability map) or raw `rgb8` (a camera frame).
pub fn is_image(frame: &Frame) -> bool {
    match &frame.payload {
        Payload::Image(_) => true,
        Payload::RawImage(r) => r.encoding == "rgb8",
        _ => false,
    }
}

/// A kept copy of a frame at its place in the session.
fn numbered_copy(mut frame: Frame, session: &str, input: &convert::FrameInput) -> Arc<Frame> {
    frame.session = session.to_string();
    frame.sequence = Some(input.sequence);
    frame.timestamp_ns = Some(input.timestamp_ns);
    Arc::new(frame)
}

/// Where a frame came from and who waits for its outcome.
struct Arrival {
    transport: Transport,
    received_at: Instant,
    reply: Option<oneshot::Sender<Result<Arc<Published>, ServiceError>>>,
}

#[derive(Default)]
struct Queue {
    pending: VecDeque<Pending>,
    last_sequence: Option<u64>,
    last_timestamp_ns: Option<u64>,
    /// On the workers' run queue or being processed.
    scheduled: bool,
    /// Frames of this session dropped before they were numbered (Zenoh samples refused at the
    /// door, pushed out of the queue or undecodable) since the last numbered one: they explain
    /// that many skipped sequence numbers, which are then not counted as missing.
    unnumbered_drops: u64,
}

impl Queue {
    /// Gives a checked frame its place after the last accepted one: the client's numbers if it
    /// gave them (strictly increasing), else the next sequence number and the arrival time
    /// (`now_ns`, or one more than the last timestamp when the clock has not passed it).
    /// Also returns how many frames the client's numbers skipped that no drop here explains
    /// (frames lost on the way: counted as missing).
    fn place(
        &mut self,
        frame: CheckedFrame,
        now_ns: u64,
    ) -> Result<(convert::FrameInput, u64), ServiceError> {
        let sequence = match (frame.sequence, self.last_sequence) {
            (Some(got), Some(last)) if got <= last => {
                return Err(ServiceError::SequenceConflict { got, last })
            }
            (Some(got), _) => got,
            (None, None) => 1,
            (None, Some(last)) => last
                .checked_add(1)
                .ok_or(ServiceError::SequenceConflict { got: last, last })?,
        };
        let timestamp_ns = match (frame.timestamp_ns, self.last_timestamp_ns) {
            (Some(got), Some(last)) if got <= last => {
                return Err(ServiceError::Timestamp { got, last })
            }
            (Some(got), _) => got,
            (None, None) => now_ns,
            (None, Some(last)) => {
                now_ns.max(last.checked_add(1).ok_or(ServiceError::Timestamp {
                    got: u64::MAX,
                    last,
                })?)
            }
        };
        let skipped = self
            .last_sequence
            .map_or(0, |last| sequence.saturating_sub(last).saturating_sub(1));
        let missing = skipped.saturating_sub(self.unnumbered_drops);
        self.unnumbered_drops = 0;
        self.last_sequence = Some(sequence);
        self.last_timestamp_ns = Some(timestamp_ns);
        Ok((frame.numbered(sequence, timestamp_ns), missing))
    }
}

/// The wall clock, ns since the Unix epoch: the timestamp of frames that carry none.
fn unix_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// One session.
pub struct Session {
    pub id: String,
    pub mode: Mode,
    pub seed: u64,
    pub config: serde_json::Map<String, serde_json::Value>,
    settings: TrackerSettings,
    queue: Mutex<Queue>,
    /// Detector, trackers and the last frame through them: what a snapshot holds. Locked for
    /// a whole frame (step and keep), so a snapshot is always taken between two frames.
    tracked: Mutex<Tracked>,
    updates: broadcast::Sender<Arc<Published>>,
    latest: Mutex<Option<Arc<Published>>>,
    /// The last [`RESUME_FRAMES`] updates, for SSE clients resuming with `Last-Event-ID`.
    recent: Mutex<VecDeque<Arc<TrackUpdate>>>,
    /// MOT rows of the last `history_frames` frames, for export (compact: 48 bytes a track).
    rows: Mutex<VecDeque<(u64, Arc<[MotRow]>)>>,
    history_frames: usize,
    accepted: AtomicU64,
    processed: AtomicU64,
    dropped: AtomicU64,
    missing: AtomicU64,
    /// Arrival to publication of the last processed frame, µs (`u64::MAX`: none yet).
    latency_us: AtomicU64,
    /// The last frame the newest snapshot written to the state store includes.
    written: Arc<Written>,
    last_activity: Mutex<Instant>,
    closed: AtomicBool,
    /// The registry's sinks, opened for this session (Zenoh first).
    sinks: Vec<Box<dyn SessionSink>>,
    /// Sinks attached while the session runs (recordings started over HTTP).
    taps: Mutex<Vec<Tap>>,
    next_tap: AtomicU64,
    /// Whether every input frame is kept in [`Published::frame`] (a sink or tap wants them).
    keep_frames: AtomicBool,
    sinks_want_frames: bool,
    /// The last camera image through the trackers.
    latest_image: Mutex<Option<Arc<Frame>>>,
    /// Why no track can start, once the session's boxes show it (particle sessions).
    score_misfit: Mutex<Option<String>>,
}

/// A session's pipeline and the last frame that went through it.
struct Tracked {
    /// Detector (camera frames) and trackers: the path `tracker replay` runs.
    pipeline: Pipeline,
    last_sequence: Option<u64>,
    last_timestamp_ns: Option<u64>,
    /// Frames through the pipeline since the last snapshot.
    since_snapshot: u64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic while holding a lock would be a bug; the data behind it stays consistent
    // (every critical section leaves it whole), so carry on rather than poison the service.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Session {
    /// Live updates from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<Arc<Published>> {
        self.updates.subscribe()
    }

    pub fn latest(&self) -> Option<Arc<Published>> {
        lock(&self.latest).clone()
    }

    /// The last camera image (compressed or raw) that went through the trackers.
    pub fn latest_image(&self) -> Option<Arc<Frame>> {
        lock(&self.latest_image).clone()
    }

    /// Attaches a sink to the running session, between two frames: `make` is told where the
    /// session is (its state before the next frame, when it has processed any), and the sink
    /// gets every frame processed after it. Returns its id for [`Session::detach`].
    pub fn attach<E>(
        &self,
        wants_frames: bool,
        make: impl FnOnce(&SessionStart<'_>) -> Result<Arc<dyn SessionSink>, E>,
    ) -> Result<TapId, E> {
        let tracked = lock(&self.tracked);
        let resumed = match tracked.last_sequence {
            Some(_) => match super::snapshot::encode(self.snapshot_of(&tracked)) {
                Ok(bytes) => Some(bytes),
                Err(e) => {
                    // A snapshot is always encodable (its floats are checked finite);
                    // should one not be, the sink starts without the state.
                    tracing::error!(session = %self.id, "cannot encode its state: {e}");
                    None
                }
            },
            None => None,
        };
        let sink = make(&SessionStart {
            id: &self.id,
            mode: self.mode,
            seed: self.seed,
            config: &self.config,
            resumed: resumed.as_deref(),
        })?;
        let id = TapId(self.next_tap.fetch_add(1, Ordering::Relaxed));
        let mut taps = lock(&self.taps);
        taps.push(Tap {
            id,
            sink,
            wants_frames,
        });
        self.update_keep_frames(&taps);
        drop(taps);
        drop(tracked);
        Ok(id)
    }

    /// Detaches a sink attached with [`Session::attach`] and closes it; `false` if it was
    /// not attached (any more).
    pub fn detach(&self, tap: TapId) -> bool {
        // Between two frames, so that a closed sink misses no frame it was sent.
        let tracked = lock(&self.tracked);
        let mut taps = lock(&self.taps);
        let Some(at) = taps.iter().position(|t| t.id == tap) else {
            return false;
        };
        let removed = taps.remove(at);
        self.update_keep_frames(&taps);
        drop(taps);
        drop(tracked);
        removed.sink.close();
        true
    }

    fn update_keep_frames(&self, taps: &[Tap]) {
        let wanted = self.sinks_want_frames || taps.iter().any(|t| t.wants_frames);
        self.keep_frames.store(wanted, Ordering::SeqCst);
    }

    /// Whether a frame of this session must be kept for [`Published::frame`].
    fn keeps(&self, frame: &Frame) -> bool {
        is_image(frame) || self.keep_frames.load(Ordering::SeqCst)
    }

    /// Closes every sink and tap (the session is removed).
    fn close_sinks(&self) {
        let taps: Vec<Tap> = lock(&self.taps).drain(..).collect();
        for t in taps {
            t.sink.close();
        }
        for s in &self.sinks {
            s.close();
        }
    }

    /// Recent updates with a sequence number after `after`, oldest first.
    pub fn recent_after(&self, after: u64) -> Vec<Arc<TrackUpdate>> {
        lock(&self.recent)
            .iter()
            .filter(|u| u.sequence > after)
            .cloned()
            .collect()
    }

    /// The kept MOT rows, oldest frame first: (sequence, rows).
    pub fn rows(&self) -> Vec<(u64, Arc<[MotRow]>)> {
        lock(&self.rows).iter().cloned().collect()
    }

    /// The session's whole state, now: taken between two frames (the pipeline's lock is held
    /// while the rest is read, and a worker holds it for a whole frame).
    pub fn snapshot(&self) -> SessionSnapshot {
        let tracked = lock(&self.tracked);
        self.snapshot_of(&tracked)
    }

    fn snapshot_of(&self, tracked: &Tracked) -> SessionSnapshot {
        SessionSnapshot {
            id: self.id.clone(),
            mode: self.mode,
            seed: self.seed,
            config_json: serde_json::Value::Object(self.config.clone()).to_string(),
            pipeline: tracked.pipeline.state(),
            last_sequence: tracked.last_sequence,
            last_timestamp_ns: tracked.last_timestamp_ns,
            recent: lock(&self.recent).iter().cloned().collect(),
            rows: lock(&self.rows).iter().cloned().collect(),
            counters: SessionCounters {
                accepted: self.accepted.load(Ordering::Relaxed),
                processed: self.processed.load(Ordering::Relaxed),
                dropped: self.dropped.load(Ordering::Relaxed),
                missing: self.missing.load(Ordering::Relaxed),
            },
            score_misfit: lock(&self.score_misfit).clone(),
        }
    }

    fn is_closed(&self) -> bool {
        self.closed.load(Ordering::SeqCst)
    }

    /// A frame of this session dropped before it was numbered (it may explain a gap).
    fn unnumbered_drop(&self) {
        lock(&self.queue).unnumbered_drops += 1;
        self.dropped.fetch_add(1, Ordering::Relaxed);
    }

    fn count_missing(&self, n: u64, transport: Transport, metrics: &Metrics) {
        if n > 0 {
            self.missing.fetch_add(n, Ordering::Relaxed);
            metrics.missing(transport, n);
        }
    }

    /// Says, once, that the session's settings do not fit its detector's scores.
    fn misfit(&self, misfit: &crate::core::score_fit::ScoreMisfit) {
        let settings = if self.config.is_empty() {
            "the service's session defaults (sessions.tracker_config)"
        } else {
            "this session's config"
        };
        let message = format!(
            "{misfit}: no track can start; calibration {} in {settings} does not fit this detector",
            self.settings.calibration_name()
        );
        tracing::warn!(session = %self.id, "{message}");
        *lock(&self.score_misfit) = Some(message);
    }

    /// Keeps a processed frame's update: latest, SSE resumption buffer, export rows.
    fn keep(&self, published: &Arc<Published>) {
        let update = &published.update;
        {
            let mut recent = lock(&self.recent);
            if recent.len() >= RESUME_FRAMES {
                recent.pop_front();
            }
            recent.push_back(update.clone());
        }
        {
            let mut rows = lock(&self.rows);
            if rows.len() >= self.history_frames {
                rows.pop_front();
            }
            let row = |t: &crate::wire::message::Track| MotRow {
                id: t.id,
                bbox: convert::track_box(t),
                existence: t.existence_probability,
            };
            rows.push_back((update.sequence, update.tracks.iter().map(row).collect()));
            debug_assert!(rows.len() <= self.history_frames);
        }
        if let Some(frame) = published.frame.as_ref().filter(|f| is_image(f)) {
            *lock(&self.latest_image) = Some(frame.clone());
        }
        *lock(&self.latest) = Some(published.clone());
    }

    pub fn queued(&self) -> usize {
        lock(&self.queue).pending.len()
    }

    /// True when nothing is waiting or being processed.
    pub fn idle(&self) -> bool {
        let q = lock(&self.queue);
        q.pending.is_empty() && !q.scheduled
    }

    pub fn info(&self) -> SessionInfo {
        let q = lock(&self.queue);
        SessionInfo {
            id: self.id.clone(),
            mode: self.mode,
            seed: self.seed,
            config: self.config.clone(),
            frames_accepted: self.accepted.load(Ordering::Relaxed),
            frames_processed: self.processed.load(Ordering::Relaxed),
            frames_dropped: self.dropped.load(Ordering::Relaxed),
            frames_missing: self.missing.load(Ordering::Relaxed),
            queued: q.pending.len() as u64,
            last_sequence: q.last_sequence,
            snapshot_sequence: self.written.get(),
            tracks: self.latest().map_or(0, |p| p.update.tracks.len() as u64),
            idle_s: lock(&self.last_activity).elapsed().as_secs_f64(),
            latency_ms: match self.latency_us.load(Ordering::Relaxed) {
                u64::MAX => None,
                us => Some(us as f64 / 1000.0),
            },
            score_misfit: lock(&self.score_misfit).clone(),
        }
    }
}

/// A frame accepted into a session's queue.
pub struct Submitted {
    pub session: Arc<Session>,
    pub sequence: u64,
    pub queued: usize,
    /// The frame's outcome, once the tracker has it (when asked for).
    pub outcome: Option<oneshot::Receiver<Result<Arc<Published>, ServiceError>>>,
}

/// All sessions of the service.
pub struct Registry {
    settings: Arc<ServiceSettings>,
    pub metrics: Arc<Metrics>,
    sessions: RwLock<BTreeMap<String, Arc<Session>>>,
    sinks: Vec<Arc<dyn Sink>>,
    draining: AtomicBool,
    next_id: AtomicU64,
    workers: Arc<Workers>,
    /// Where sessions are kept across restarts (`--state-dir`), if anywhere.
    snapshots: Option<Arc<Snapshots>>,
}

/// Why a session closes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Close {
    /// `DELETE`: its snapshot goes too.
    Deleted,
    /// No frame for `idle_timeout_s`: its snapshot goes too.
    Idle,
    /// The service stops: its snapshot stays, to be restored at the next start.
    Shutdown,
}

impl Close {
    pub fn as_str(self) -> &'static str {
        match self {
            Close::Deleted => "deleted",
            Close::Idle => "idle",
            Close::Shutdown => "shutdown",
        }
    }
}

/// What a start-up restore found.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Restored {
    pub sessions: usize,
    pub rejected: usize,
}

impl Registry {
    /// Starts the worker threads; they stop when the registry is dropped. With `snapshots`,
    /// sessions are written there (call [`Registry::restore_all`] before taking frames).
    pub fn new(
        settings: Arc<ServiceSettings>,
        metrics: Arc<Metrics>,
        sinks: Vec<Arc<dyn Sink>>,
        snapshots: Option<Arc<Snapshots>>,
    ) -> Self {
        Registry {
            sessions: RwLock::new(BTreeMap::new()),
            sinks,
            draining: AtomicBool::new(false),
            next_id: AtomicU64::new(1),
            workers: Workers::start(
                settings.sessions.workers,
                metrics.clone(),
                settings.limits,
                snapshots.clone(),
            ),
            settings,
            metrics,
            snapshots,
        }
    }

    pub fn snapshots(&self) -> Option<&Arc<Snapshots>> {
        self.snapshots.as_ref()
    }

    /// Queues a snapshot of every session (graceful shutdown), then waits until all are
    /// written and stops the writer.
    pub fn snapshot_all_and_stop(&self) {
        let Some(snapshots) = &self.snapshots else {
            return;
        };
        for s in self.list() {
            snapshots.save(s.snapshot(), &s.written, || s.is_closed());
        }
        snapshots.flush_and_stop();
    }

    /// Restores every session the store holds (start-up, before the service takes frames).
    /// A snapshot that cannot be read or restored is logged, counted and moved aside; it never
    /// stops the others.
    pub fn restore_all(&self) -> Restored {
        let Some(snapshots) = &self.snapshots else {
            return Restored::default();
        };
        let store = snapshots.store();
        let stored = match store.list() {
            Ok(stored) => stored,
            Err(e) => {
                tracing::error!("cannot list the state store: {e}");
                return Restored::default();
            }
        };
        let mut restored = Restored::default();
        for (name, bytes) in stored {
            let result = bytes
                .map_err(|e| (format!("cannot read it: {e}"), "unreadable"))
                .and_then(|bytes| {
                    self.restore(&name, &bytes)
                        .map_err(|e| (e.to_string(), e.code().as_str()))
                });
            match result {
                Ok(session) => {
                    restored.sessions += 1;
                    // The file it came from holds that much already.
                    session.written.set(lock(&session.tracked).last_sequence);
                    tracing::info!(
                        session = %session.id,
                        last_sequence = ?session.info().last_sequence,
                        "session restored"
                    );
                }
                Err((message, reason)) => {
                    restored.rejected += 1;
                    self.metrics.snapshot_rejected(reason);
                    match store.reject(&name) {
                        Ok(to) => tracing::warn!(
                            snapshot = %name,
                            "snapshot not restored ({message}); moved to {to}"
                        ),
                        Err(e) => tracing::error!(
                            snapshot = %name,
                            "snapshot not restored ({message}), and not moved aside: {e}"
                        ),
                    }
                }
            }
        }
        restored
    }

    /// A session from its snapshot's bytes (start-up restore, `PUT …/snapshot`), under the id
    /// `id`, which must be the snapshot's own. The session continues exactly where the one
    /// that wrote the snapshot was; it is written to the store at once.
    pub fn restore(&self, id: &str, bytes: &[u8]) -> Result<Arc<Session>, ServiceError> {
        let snapshot = super::snapshot::decode(bytes)?;
        if snapshot.id != id || snapshot.pipeline.name != id {
            return Err(ServiceError::SnapshotMismatch {
                path: id.to_string(),
                inside: snapshot.id,
            });
        }
        let config: serde_json::Map<String, serde_json::Value> =
            serde_json::from_str(&snapshot.config_json)
                .map_err(|e| ServiceError::SnapshotState(format!("its config: {e}")))?;
        let settings = self.settings_for(snapshot.mode, &config)?;
        let pipeline = Pipeline::from_state(
            &settings,
            self.settings.limits.max_classes,
            snapshot.pipeline,
        )
        .map_err(|e: StateError| ServiceError::SnapshotState(e.to_string()))?;
        let tracked = Tracked {
            pipeline,
            last_sequence: snapshot.last_sequence,
            last_timestamp_ns: snapshot.last_timestamp_ns,
            since_snapshot: 0,
        };
        let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
        self.check_room(&sessions, Some(id))?;
        let session = self.session(
            id.to_string(),
            snapshot.mode,
            snapshot.seed,
            config,
            settings,
            tracked,
            Some(bytes),
        );
        {
            let mut q = lock(&session.queue);
            q.last_sequence = snapshot.last_sequence;
            q.last_timestamp_ns = snapshot.last_timestamp_ns;
        }
        let keep_recent = snapshot.recent.len().saturating_sub(RESUME_FRAMES);
        *lock(&session.recent) = snapshot.recent.into_iter().skip(keep_recent).collect();
        let keep_rows = snapshot.rows.len().saturating_sub(session.history_frames);
        *lock(&session.rows) = snapshot.rows.into_iter().skip(keep_rows).collect();
        *lock(&session.latest) = lock(&session.recent).back().map(|update| {
            Arc::new(Published {
                update: update.clone(),
                uncertainty: None,
                frame: None,
                received_at: Instant::now(),
            })
        });
        let c = snapshot.counters;
        session.accepted.store(c.accepted, Ordering::Relaxed);
        session.processed.store(c.processed, Ordering::Relaxed);
        session.dropped.store(c.dropped, Ordering::Relaxed);
        session.missing.store(c.missing, Ordering::Relaxed);
        *lock(&session.score_misfit) = snapshot.score_misfit;
        sessions.insert(id.to_string(), session.clone());
        drop(sessions);
        self.metrics.snapshot_restored();
        self.save(&session);
        Ok(session)
    }

    /// Queues a snapshot of the session as it is now.
    fn save(&self, session: &Arc<Session>) {
        if let Some(snapshots) = &self.snapshots {
            snapshots.save(session.snapshot(), &session.written, || session.is_closed());
        }
    }

    /// The tracker settings of a session of `mode` with `config` (empty: the defaults).
    fn settings_for(
        &self,
        mode: Mode,
        config: &serde_json::Map<String, serde_json::Value>,
    ) -> Result<TrackerSettings, ServiceError> {
        let defaults = &self.settings.sessions;
        if config.is_empty() {
            return Ok(defaults.settings(mode).clone());
        }
        Ok(settings_from_json(
            mode,
            config,
            &defaults.base_dir,
            defaults.particle.default_class(),
        )?)
    }

    /// Refuses a new session while draining, at the session limit, or when `id` is taken or
    /// no name.
    fn check_room(
        &self,
        sessions: &BTreeMap<String, Arc<Session>>,
        id: Option<&str>,
    ) -> Result<(), ServiceError> {
        if self.draining() {
            return Err(ServiceError::Draining);
        }
        if let Some(id) = id {
            if !valid_name(id) {
                return Err(ServiceError::InvalidSessionId(id.to_string()));
            }
            if sessions.contains_key(id) {
                return Err(ServiceError::SessionExists(id.to_string()));
            }
        }
        let limit = self.settings.sessions.max_sessions;
        if sessions.len() >= limit {
            return Err(ServiceError::SessionLimit(limit));
        }
        Ok(())
    }

    /// A new session's shell around `tracked` (not yet registered), its sinks opened;
    /// `resumed`: the snapshot it continues from.
    #[allow(clippy::too_many_arguments)]
    fn session(
        &self,
        id: String,
        mode: Mode,
        seed: u64,
        config: serde_json::Map<String, serde_json::Value>,
        settings: TrackerSettings,
        tracked: Tracked,
        resumed: Option<&[u8]>,
    ) -> Arc<Session> {
        let start = SessionStart {
            id: &id,
            mode,
            seed,
            config: &config,
            resumed,
        };
        let sinks = self.sinks.iter().map(|s| s.open(&start)).collect();
        let sinks_want_frames = self.sinks.iter().any(|s| s.wants_frames());
        Arc::new(Session {
            sinks,
            taps: Mutex::new(Vec::new()),
            next_tap: AtomicU64::new(1),
            keep_frames: AtomicBool::new(sinks_want_frames),
            sinks_want_frames,
            latest_image: Mutex::new(None),
            id,
            mode,
            seed,
            config,
            settings,
            queue: Mutex::new(Queue::default()),
            tracked: Mutex::new(tracked),
            updates: broadcast::channel(64).0,
            latest: Mutex::new(None),
            recent: Mutex::new(VecDeque::new()),
            rows: Mutex::new(VecDeque::new()),
            history_frames: self.settings.sessions.history_frames,
            accepted: AtomicU64::new(0),
            processed: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            missing: AtomicU64::new(0),
            latency_us: AtomicU64::new(u64::MAX),
            written: Arc::new(Written::default()),
            last_activity: Mutex::new(Instant::now()),
            closed: AtomicBool::new(false),
            score_misfit: Mutex::new(None),
        })
    }

    pub fn settings(&self) -> &ServiceSettings {
        &self.settings
    }

    pub fn get(&self, id: &str) -> Option<Arc<Session>> {
        self.sessions
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(id)
            .cloned()
    }

    pub fn list(&self) -> Vec<Arc<Session>> {
        self.sessions
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .values()
            .cloned()
            .collect()
    }

    pub fn gauges(&self) -> Gauges {
        let sessions = self.list();
        Gauges {
            sessions: sessions.len() as u64,
            queued_frames: sessions.iter().map(|s| s.queued() as u64).sum(),
            ready: !self.draining(),
        }
    }

    pub fn draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// Stops intake: from now on frames and new sessions are refused (`draining`).
    pub fn start_draining(&self) {
        self.draining.store(true, Ordering::SeqCst);
    }

    /// Waits (blocking) until every queue is empty and no worker runs, or `timeout` passes.
    /// Returns whether everything finished.
    pub fn wait_idle(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            if self.list().iter().all(|s| s.idle()) {
                return true;
            }
            if Instant::now() >= deadline {
                return false;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Creates a session from a spec (HTTP) or with the defaults (`SessionSpec::default()`).
    pub fn create(&self, spec: SessionSpec) -> Result<Arc<Session>, ServiceError> {
        if self.draining() {
            return Err(ServiceError::Draining);
        }
        let mode = spec.mode.unwrap_or(self.settings.sessions.mode);
        let config = spec.config.unwrap_or_default();
        let settings = self.settings_for(mode, &config)?;
        let seed = spec.seed.unwrap_or(0);
        let mut sessions = self.sessions.write().unwrap_or_else(|e| e.into_inner());
        let id = match spec.id {
            Some(id) => id,
            None => loop {
                let id = format!("session_{}", self.next_id.fetch_add(1, Ordering::Relaxed));
                if !sessions.contains_key(&id) {
                    break id;
                }
            },
        };
        self.check_room(&sessions, Some(&id))?;
        let pipeline = Pipeline::new(&id, seed, &settings, self.settings.limits.max_classes)
            .expect("tracker settings are validated when they are read");
        let tracked = Tracked {
            pipeline,
            last_sequence: None,
            last_timestamp_ns: None,
            since_snapshot: 0,
        };
        let session = self.session(id.clone(), mode, seed, config, settings, tracked, None);
        sessions.insert(id, session.clone());
        drop(sessions);
        self.metrics.session_created();
        // Kept from the start: a session killed before its first periodic snapshot comes back
        // with its config, not as a default session made by the resent frames.
        self.save(&session);
        Ok(session)
    }

    /// Closes a session: waiting frames are dropped (`session_closed`), its Zenoh outputs
    /// undeclared once the last reference goes.
    pub fn remove(&self, id: &str, reason: Close) -> Option<Arc<Session>> {
        let session = self
            .sessions
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .remove(id)?;
        session.closed.store(true, Ordering::SeqCst);
        if let (Some(snapshots), Close::Deleted | Close::Idle) = (&self.snapshots, reason) {
            snapshots.remove(id);
        }
        let pending: Vec<Pending> = lock(&session.queue).pending.drain(..).collect();
        for p in pending {
            self.metrics
                .dropped(p.arrival.transport, ErrorCode::SessionClosed);
            session.dropped.fetch_add(1, Ordering::Relaxed);
            if let Some(reply) = p.arrival.reply {
                let _ = reply.send(Err(ServiceError::SessionClosed));
            }
        }
        session.close_sinks();
        self.metrics.session_closed(reason.as_str());
        Some(session)
    }

    /// Closes sessions without a frame for `idle_timeout_s`; returns how many.
    pub fn expire_idle(&self) -> usize {
        let timeout = Duration::from_secs_f64(self.settings.sessions.idle_timeout_s);
        let stale: Vec<String> = self
            .list()
            .into_iter()
            .filter(|s| s.idle() && lock(&s.last_activity).elapsed() > timeout)
            .map(|s| s.id.clone())
            .collect();
        for id in &stale {
            self.remove(id, Close::Idle);
        }
        stale.len()
    }

    /// Checks a frame for session `id` against the session's mode and the limits; a session
    /// that does not exist is created with the defaults (when allowed), but only for a frame
    /// that passes, so a bad frame never leaves a session behind.
    /// Also returns the frame's copy when the session keeps it (see [`Published::frame`]).
    fn check_for_session(
        &self,
        id: &str,
        frame: Frame,
    ) -> Result<(Arc<Session>, CheckedFrame, Option<Frame>), ServiceError> {
        check_session_name(&frame, id)?;
        let limits = &self.settings.limits;
        if let Some(s) = self.get(id) {
            let kept = s.keeps(&frame).then(|| frame.clone());
            let checked = convert::frame_input(frame, s.mode, s.settings.default_class(), limits)?;
            return Ok((s, checked, kept));
        }
        if !self.settings.sessions.auto_create {
            return Err(ServiceError::UnknownSession(id.to_string()));
        }
        let kept = (is_image(&frame) || self.sinks.iter().any(|s| s.wants_frames()))
            .then(|| frame.clone());
        let defaults = &self.settings.sessions;
        let checked = convert::frame_input(
            frame,
            defaults.mode,
            defaults.settings(defaults.mode).default_class(),
            limits,
        )?;
        let session = match self.create(SessionSpec {
            id: Some(id.to_string()),
            ..SessionSpec::default()
        }) {
            Ok(s) => s,
            // Another request created it meanwhile: the frame was checked for the default mode.
            Err(ServiceError::SessionExists(_)) => self
                .get(id)
                .filter(|s| s.mode == defaults.mode)
                .ok_or_else(|| ServiceError::UnknownSession(id.to_string()))?,
            Err(e) => return Err(e),
        };
        Ok((session, checked, kept))
    }

    /// Checks a frame for session `id` (creating the session when allowed), numbers it if it
    /// carries no numbers, and queues it. The caller has counted the frame as received and
    /// counts the error as a drop.
    pub fn submit(
        &self,
        id: &str,
        frame: Frame,
        transport: Transport,
        received_at: Instant,
        want_outcome: bool,
    ) -> Result<Submitted, ServiceError> {
        if self.draining() {
            return Err(ServiceError::Draining);
        }
        let (session, checked, kept) = self.check_for_session(id, frame)?;
        let (reply, outcome) = if want_outcome {
            let (tx, rx) = oneshot::channel();
            (Some(tx), Some(rx))
        } else {
            (None, None)
        };
        let mut q = self.queue_with_room(&session)?;
        let (input, missing) = q.place(checked, unix_now_ns())?;
        session.count_missing(missing, transport, &self.metrics);
        let kept = kept.map(|f| numbered_copy(f, id, &input));
        let sequence = input.sequence;
        let queued = self.enqueue(
            &session,
            &mut q,
            Pending {
                work: Work::Ready(input, kept),
                arrival: Arrival {
                    transport,
                    received_at,
                    reply,
                },
            },
        );
        drop(q);
        Ok(Submitted {
            session,
            sequence,
            queued,
            outcome,
        })
    }

    /// Queues a Zenoh sample for session `id` as it came: it is decoded, checked and numbered
    /// when its turn comes (a refusal then is a counted drop, as here). The first frame of a
    /// session that does not exist yet is checked at once, so a malformed sample never
    /// creates a session.
    pub fn submit_sample(
        &self,
        id: &str,
        bytes: Vec<u8>,
        encoding: FrameEncoding,
        received_at: Instant,
    ) -> Result<(), ServiceError> {
        if self.draining() {
            return Err(ServiceError::Draining);
        }
        let Some(session) = self.get(id) else {
            let frame = decode::decode_frame(&bytes, encoding)?;
            return self
                .submit(id, frame, Transport::Zenoh, received_at, false)
                .map(|_| ());
        };
        let mut q = self.queue_with_room(&session)?;
        self.enqueue(
            &session,
            &mut q,
            Pending {
                work: Work::Sample { bytes, encoding },
                arrival: Arrival {
                    transport: Transport::Zenoh,
                    received_at,
                    reply: None,
                },
            },
        );
        Ok(())
    }

    /// A Zenoh sample for session `id` refused at the door (the caller counted the drop): the
    /// session, if it exists, counts it, and it explains one skipped sequence number.
    pub fn sample_refused(&self, id: &str) {
        if let Some(session) = self.get(id) {
            session.unnumbered_drop();
        }
    }

    /// The session's queue, locked, if it takes one more frame: the session is open and, under
    /// the `reject` policy, its queue is not full.
    fn queue_with_room<'a>(
        &self,
        session: &'a Session,
    ) -> Result<MutexGuard<'a, Queue>, ServiceError> {
        let q = lock(&session.queue);
        if session.closed.load(Ordering::SeqCst) {
            return Err(ServiceError::UnknownSession(session.id.clone()));
        }
        let capacity = self.settings.sessions.queue_frames;
        if q.pending.len() >= capacity && self.settings.sessions.queue_policy == QueuePolicy::Reject
        {
            return Err(ServiceError::QueueFull(capacity));
        }
        Ok(q)
    }

    /// Puts a frame at the end of the session's queue (a full queue under `latest_wins` drops
    /// its oldest frame first) and schedules the session; returns the queue's length.
    fn enqueue(&self, session: &Arc<Session>, q: &mut Queue, pending: Pending) -> usize {
        if q.pending.len() >= self.settings.sessions.queue_frames {
            if let Some(old) = q.pending.pop_front() {
                self.metrics
                    .dropped(old.arrival.transport, ErrorCode::QueueOverflow);
                session.dropped.fetch_add(1, Ordering::Relaxed);
                if matches!(old.work, Work::Sample { .. }) {
                    q.unnumbered_drops += 1;
                }
                if let Some(reply) = old.arrival.reply {
                    let _ = reply.send(Err(ServiceError::Overflowed));
                }
            }
        }
        q.pending.push_back(pending);
        session.accepted.fetch_add(1, Ordering::Relaxed);
        *lock(&session.last_activity) = Instant::now();
        if !q.scheduled {
            q.scheduled = true;
            self.workers.schedule(session.clone());
        }
        q.pending.len()
    }
}

/// A frame that names a session must name the one it was sent to.
fn check_session_name(frame: &Frame, id: &str) -> Result<(), ServiceError> {
    if !frame.session.is_empty() && frame.session != id {
        return Err(FrameError::SessionMismatch {
            path: id.to_string(),
            body: frame.session.clone(),
        }
        .into());
    }
    Ok(())
}

impl Drop for Registry {
    fn drop(&mut self) {
        self.workers.stop();
    }
}

/// The threads that run the trackers: sessions with queued frames wait on one run queue, and a
/// worker takes a session, processes one frame, and puts the session back at the end if it
/// has more. So every busy session gets its turn, and the threads that take frames in (HTTP,
/// Zenoh) compete with a fixed number of workers, however many sessions there are.
struct Workers {
    runnable: Mutex<RunQueue>,
    wake: Condvar,
    metrics: Arc<Metrics>,
    detectors: Detectors,
    limits: FrameLimits,
    snapshots: Option<Arc<Snapshots>>,
}

#[derive(Default)]
struct RunQueue {
    sessions: VecDeque<Arc<Session>>,
    stopped: bool,
}

/// The nice value of worker threads: below the threads that take frames in and publish
/// updates (HTTP, Zenoh, the runtime), so that when the workers have more than the CPU can do,
/// intake still runs at once and the queues shed the excess instead of the transports
/// buffering it (Linux's scheduler gives a thread at nice 10 about a tenth of the weight of
/// one at 0).
const WORKER_NICE: i32 = 10;

/// Lowers the calling thread's scheduling priority to `nice` (Linux: nice values are per
/// thread). Elsewhere, or if refused, the thread keeps its priority.
pub(super) fn lower_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid and setpriority take plain integers and touch no memory of ours.
        let done = unsafe {
            let tid = libc::gettid();
            libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice)
        };
        if done != 0 {
            tracing::debug!(
                "thread keeps its priority: {}",
                std::io::Error::last_os_error()
            );
        }
    }
}

impl Workers {
    fn start(
        threads: usize,
        metrics: Arc<Metrics>,
        limits: FrameLimits,
        snapshots: Option<Arc<Snapshots>>,
    ) -> Arc<Self> {
        let workers = Arc::new(Workers {
            runnable: Mutex::new(RunQueue::default()),
            wake: Condvar::new(),
            metrics,
            detectors: Detectors::default(),
            limits,
            snapshots,
        });
        for i in 0..threads.max(1) {
            let w = workers.clone();
            std::thread::Builder::new()
                .name(format!("tracker-worker-{i}"))
                .spawn(move || {
                    lower_priority(WORKER_NICE);
                    w.run()
                })
                .expect("spawning a worker thread");
        }
        workers
    }

    fn schedule(&self, session: Arc<Session>) {
        lock(&self.runnable).sessions.push_back(session);
        self.wake.notify_one();
    }

    fn stop(&self) {
        lock(&self.runnable).stopped = true;
        self.wake.notify_all();
    }

    fn run(&self) {
        loop {
            let session = {
                let mut run = lock(&self.runnable);
                loop {
                    if run.stopped {
                        return;
                    }
                    if let Some(s) = run.sessions.pop_front() {
                        break s;
                    }
                    run = self.wake.wait(run).unwrap_or_else(|e| e.into_inner());
                }
            };
            if process_one(&session, self) {
                self.schedule(session);
            }
        }
    }
}

/// The detectors sessions share, loaded on first use (a service without camera input never
/// loads ONNX Runtime).
#[derive(Default)]
pub struct Detectors {
    occupancy: OnceLock<Result<Arc<OccupancyNet>, String>>,
    /// Box detectors by name; each session runs its own head (see [`BoxHead`]).
    boxes: Mutex<HashMap<String, Arc<BoxDetector>>>,
}

impl Detectors {
    /// The occupancy network (loaded on first use; a failed load is kept: the network is
    /// compiled into the binary, so a failure is ONNX Runtime's and will not go away).
    fn occupancy_net(&self) -> Result<Arc<OccupancyNet>, String> {
        self.occupancy
            .get_or_init(|| {
                OccupancyNet::shipped(1)
                    .map(Arc::new)
                    .map_err(|e| e.to_string())
            })
            .clone()
    }

    /// A fresh head of the named box detector (loading the detector on first use). A failed
    /// load is not kept: installing the detector later makes the next frame work.
    fn box_head(&self, name: &str) -> Result<BoxHead, String> {
        let detector = {
            let mut boxes = lock(&self.boxes);
            match boxes.get(name) {
                Some(d) => d.clone(),
                None => {
                    let dir = boxes::installed(name)?;
                    let d = BoxDetector::load(&dir, 1).map_err(|e| e.to_string())?;
                    boxes.insert(name.to_string(), d.clone());
                    d
                }
            }
        };
        detector.head().map_err(|e| e.to_string())
    }
}

/// The detector a session's camera frames go through, attached to its pipeline on the first
/// one. A detector that fails to load is not attached: the frame is dropped (`no_detector`),
/// and the next camera frame tries again.
fn attach_camera(
    pipeline: &mut Pipeline,
    settings: &TrackerSettings,
    detectors: &Detectors,
) -> Result<(), String> {
    let camera = match settings {
        TrackerSettings::Occupancy(o) => Camera::occupancy(detectors.occupancy_net()?, o),
        TrackerSettings::Particle { settings, .. } => {
            Camera::boxes(detectors.box_head(&settings.camera.name)?, settings)
        }
    };
    pipeline.attach_camera(camera);
    Ok(())
}

/// Takes the session's next frame (decoding and checking a Zenoh sample first) and processes
/// it. Returns whether more frames wait (the session stays scheduled) or not (it is not).
fn process_one(session: &Session, workers: &Workers) -> bool {
    let next = lock(&session.queue).pending.pop_front();
    if let Some(Pending { work, arrival }) = next {
        let input = match work {
            Work::Ready(input, kept) => Ok((input, kept)),
            Work::Sample { bytes, encoding } => {
                // The arrival time, for a frame that carries no timestamp.
                let arrived_ns = unix_now_ns().saturating_sub(
                    u64::try_from(arrival.received_at.elapsed().as_nanos()).unwrap_or(u64::MAX),
                );
                take_sample(session, &bytes, encoding, workers, arrived_ns)
            }
        };
        match input {
            Ok((input, kept)) => step_and_publish(session, workers, input, kept, arrival),
            Err(e) => {
                tracing::warn!(session = %session.id, "Zenoh frame dropped: {e}");
                workers.metrics.dropped(arrival.transport, e.code());
                if matches!(e, ServiceError::SequenceConflict { .. }) {
                    // A late or repeated number: it fills no gap.
                    session.dropped.fetch_add(1, Ordering::Relaxed);
                } else {
                    session.unnumbered_drop();
                }
            }
        }
    }
    unschedule(session)
}

/// After one frame: the session stays scheduled while frames wait, else it leaves the run
/// queue (a new frame schedules it again).
fn unschedule(session: &Session) -> bool {
    let mut q = lock(&session.queue);
    if q.pending.is_empty() {
        q.scheduled = false;
        false
    } else {
        true
    }
}

/// A Zenoh sample at its turn: decoded, checked against the session's mode and limits, and
/// numbered (refused as late or repeated here, as at the door for HTTP frames).
fn take_sample(
    session: &Session,
    bytes: &[u8],
    encoding: FrameEncoding,
    workers: &Workers,
    arrived_ns: u64,
) -> Result<(convert::FrameInput, Option<Arc<Frame>>), ServiceError> {
    let frame = decode::decode_frame(bytes, encoding)?;
    check_session_name(&frame, &session.id)?;
    let kept = session.keeps(&frame).then(|| frame.clone());
    let checked = convert::frame_input(
        frame,
        session.mode,
        session.settings.default_class(),
        &workers.limits,
    )?;
    let (input, missing) = lock(&session.queue).place(checked, arrived_ns)?;
    session.count_missing(missing, Transport::Zenoh, &workers.metrics);
    let kept = kept.map(|f| numbered_copy(f, &session.id, &input));
    Ok((input, kept))
}

/// Runs one numbered frame through the session's detector and trackers and publishes the
/// update, or counts the frame as dropped. Every `snapshot_every_frames` frames through the
/// pipeline, a copy of the session's state goes to the snapshot writer.
fn step_and_publish(
    session: &Session,
    workers: &Workers,
    input: convert::FrameInput,
    frame: Option<Arc<Frame>>,
    arrival: Arrival,
) {
    let (metrics, detectors) = (workers.metrics.as_ref(), &workers.detectors);
    let Arrival {
        transport,
        received_at,
        reply,
    } = arrival;
    let started = Instant::now();
    let (sequence, timestamp_ns) = (input.sequence, input.timestamp_ns);
    let mut tracked = lock(&session.tracked);
    let camera_frame = matches!(input.content, FrameContent::Camera { .. });
    let result = if camera_frame && !tracked.pipeline.has_camera() {
        attach_camera(&mut tracked.pipeline, &session.settings, detectors)
            .map_err(|message| (message, ErrorCode::NoDetector))
    } else {
        Ok(())
    }
    .and_then(|()| {
        tracked
            .pipeline
            .step(input)
            .map_err(|e| (e.to_string(), e.code()))
    });
    tracked.last_sequence = Some(sequence);
    tracked.last_timestamp_ns = Some(timestamp_ns);
    let outcome = match result {
        Ok(out) => {
            metrics.processed(started.elapsed(), out.skipped_boxes);
            if let Some(misfit) = out.score_misfit {
                session.misfit(&misfit);
            }
            session.processed.fetch_add(1, Ordering::Relaxed);
            let published = Arc::new(Published {
                update: Arc::new(out.update),
                uncertainty: out.uncertainty.map(Arc::new),
                frame,
                received_at,
            });
            session.keep(&published);
            Ok(published)
        }
        Err((message, code)) => {
            tracing::warn!(session = %session.id, sequence, "frame dropped: {message}");
            metrics.dropped(transport, code);
            session.dropped.fetch_add(1, Ordering::Relaxed);
            Err(ServiceError::Step(message, code))
        }
    };
    if let Some(snapshots) = &workers.snapshots {
        tracked.since_snapshot += 1;
        if tracked.since_snapshot >= snapshots.every_frames {
            tracked.since_snapshot = 0;
            snapshots.save(session.snapshot_of(&tracked), &session.written, || {
                session.is_closed()
            });
        }
    }
    // Taps get the frame before the pipeline's lock goes, so that one attached or detached
    // between two frames gets exactly the frames after its start (see `Session::attach`).
    if let (Ok(published), false) = (&outcome, session.is_closed()) {
        for tap in lock(&session.taps).iter() {
            tap.sink.publish(published, metrics);
        }
    }
    drop(tracked);
    if let Ok(published) = &outcome {
        if !session.is_closed() {
            for sink in &session.sinks {
                sink.publish(published, metrics);
            }
        }
        // No receiver is fine: nobody is streaming this session.
        let _ = session.updates.send(published.clone());
        let age = received_at.elapsed();
        metrics.published_age(age);
        let us = u64::try_from(age.as_micros()).unwrap_or(u64::MAX - 1);
        session.latency_us.store(us, Ordering::Relaxed);
    }
    if let Some(reply) = reply {
        let _ = reply.send(outcome);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(sequence: Option<u64>) -> CheckedFrame {
        CheckedFrame {
            sequence,
            timestamp_ns: sequence.map(|s| s * 10),
            content: FrameContent::Boxes(BTreeMap::new()),
            skipped_boxes: 0,
        }
    }

    #[test]
    fn skipped_numbers_are_missing_unless_a_drop_here_explains_them() {
        let mut q = Queue::default();
        let missing = |q: &mut Queue, s: Option<u64>| q.place(frame(s), 1_000).unwrap().1;
        assert_eq!(missing(&mut q, Some(5)), 0, "a first frame skips nothing");
        assert_eq!(missing(&mut q, Some(6)), 0);
        assert_eq!(missing(&mut q, Some(9)), 2);
        // Two samples dropped before they were numbered explain two of three skipped numbers.
        q.unnumbered_drops = 2;
        assert_eq!(missing(&mut q, Some(13)), 1);
        assert_eq!(q.unnumbered_drops, 0, "explanations do not carry over");
        q.unnumbered_drops = 5;
        assert_eq!(missing(&mut q, Some(14)), 0);
        assert_eq!(missing(&mut q, Some(16)), 1);
        assert_eq!(
            missing(&mut q, None),
            0,
            "an unnumbered frame takes the next number"
        );
        assert_eq!(q.last_sequence, Some(17));
        assert!(q.place(frame(Some(17)), 1_000).is_err());
    }
}
