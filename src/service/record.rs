//! Recordings: a session's traffic as one MCAP file, `<dir>/<session id>.mcap`.
//!
//! Channels are named after the Zenoh keys (`tracker/@v1/<platform>/sessions/<id>/in/frames`,
//! `…/out/tracks`, `…/out/uncertainty`), protobuf with the proto's whole descriptor set as the
//! schema, so any MCAP reader decodes them. Messages go into zstd chunks, with message and
//! chunk indexes and a summary at the end; a [`SESSION_METADATA`] record at the start holds
//! what a replay needs (id, mode, seed, config and the defaults behind an empty one), and a
//! recording started mid-session carries the session's snapshot as the attachment
//! [`SNAPSHOT_ATTACHMENT`], so its replay continues from that state.
//!
//! Threads: a recording's [`SessionSink::publish`] runs on a tracker worker and only queues the
//! frame's pieces (`Arc`s) for the one writer thread of the [`Recorder`], which encodes,
//! compresses and writes. The queue is bounded ([`QUEUE_FRAMES`], [`QUEUE_BYTES`]): a frame
//! that finds it full is left out of the recording and counted (the worker never waits on the
//! disk). The writer finishes every recording's open chunk at least every
//! `record.chunk_interval_s` and hands it to the OS, so a killed service (SIGKILL) leaves files
//! that read up to their last whole chunk (`formats::mcap`).

use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, ErrorKind};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use prost::Message as _;
use serde::Serialize;
use thiserror::Error;
use utoipa::ToSchema;

use super::config::ServiceSettings;
use super::metrics::Metrics;
use super::registry::{Published, Session, SessionSink, SessionStart, Sink, TapId};
use crate::formats::mcap::{
    END_METADATA, FRAMES_SUFFIX, PROTOBUF, SESSION_METADATA, SNAPSHOT_ATTACHMENT,
    SNAPSHOT_MEDIA_TYPE, TRACKS_SUFFIX, UNCERTAINTY_SUFFIX,
};
use crate::pipeline::TrackerSettings;
use crate::wire::message::{Frame, Mode, TrackUpdate, UncertaintyMap};
use crate::wire::{encoding, pb};

/// Frames waiting for the writer, all recordings together: beyond, a frame is left out of its
/// recording (counted), so a slow disk never holds up a tracker worker. 4096 frames are about
/// 2 s of 64 sessions at 30 frames/s.
pub const QUEUE_FRAMES: usize = 4096;
/// Payload bytes waiting for the writer (camera frames are large): beyond, frames are left out.
pub const QUEUE_BYTES: usize = 256 << 20;
/// Target uncompressed size of a chunk (MCAP's default); a chunk is also finished every
/// `chunk_interval_s`.
pub const CHUNK_BYTES: u64 = 1 << 20;
/// How long `DELETE …/recording` waits for the writer to finish the file.
const FINISH_TIMEOUT: Duration = Duration::from_secs(10);

#[derive(Debug, Error)]
pub enum RecordError {
    #[error("the service records nothing: start it with --record DIR (config [record] dir)")]
    Unavailable,
    #[error("session \"{0}\" is being recorded already")]
    Active(String),
    #[error("session \"{0}\" is not being recorded")]
    NotRecording(String),
    #[error("cannot create a recording in {}: {source}", dir.display())]
    Create {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the recording writer has stopped")]
    Stopped,
}

/// A recording as `POST` and `DELETE …/recording` report it.
#[derive(Clone, Debug, PartialEq, Serialize, ToSchema)]
pub struct RecordingInfo {
    pub session: String,
    /// The MCAP file.
    pub path: String,
    /// Frames written to the file so far (when stopped: all of them).
    pub frames_recorded: u64,
    /// Frames left out because the writer was behind.
    pub frames_dropped: u64,
    /// Whether the file is finished (summary and footer written).
    pub finished: bool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// What every recording's metadata says about the service's defaults.
#[derive(Clone, Debug)]
struct Context {
    prefix: String,
    dir: PathBuf,
    chunk_interval: Duration,
    /// Metadata entries shared by every recording (defaults, limits, history size).
    shared: BTreeMap<String, String>,
}

/// The service's recordings: the `--record` sink of every session, and the ones started and
/// stopped over HTTP.
pub struct Recorder {
    context: Context,
    every_session: bool,
    jobs: mpsc::Sender<Job>,
    queue: Arc<QueueBudget>,
    /// The recording of each session (the newest); a closed one counts as none.
    active: Mutex<HashMap<String, Active>>,
    next_key: AtomicU64,
    writer: Mutex<Option<JoinHandle<()>>>,
}

struct Active {
    recording: Arc<Recording>,
    /// Set when it was started over HTTP: detached to stop it.
    tap: Option<TapId>,
}

/// What waits for the writer thread, counted so that the queue stays bounded.
#[derive(Default)]
struct QueueBudget {
    frames: AtomicUsize,
    bytes: AtomicUsize,
}

impl QueueBudget {
    /// Takes room for one frame of `bytes`, or `false` when the queue is full.
    fn take(&self, bytes: usize) -> bool {
        if self.frames.fetch_add(1, Ordering::SeqCst) >= QUEUE_FRAMES
            || self.bytes.fetch_add(bytes, Ordering::SeqCst) >= QUEUE_BYTES
        {
            self.give(bytes);
            return false;
        }
        true
    }

    fn give(&self, bytes: usize) {
        self.frames.fetch_sub(1, Ordering::SeqCst);
        self.bytes.fetch_sub(bytes, Ordering::SeqCst);
    }
}

/// One recording (one file), shared by its sink and the writer thread.
pub struct Recording {
    key: u64,
    session: String,
    path: PathBuf,
    open: AtomicBool,
    written: AtomicU64,
    dropped: AtomicU64,
    /// Set by the writer when the file is finished (or failed).
    finished: Mutex<Option<Result<(), String>>>,
    finished_signal: Condvar,
    jobs: mpsc::Sender<Job>,
    queue: Arc<QueueBudget>,
}

impl Recording {
    fn info(&self) -> RecordingInfo {
        RecordingInfo {
            session: self.session.clone(),
            path: self.path.display().to_string(),
            frames_recorded: self.written.load(Ordering::SeqCst),
            frames_dropped: self.dropped.load(Ordering::SeqCst),
            finished: lock(&self.finished).is_some(),
        }
    }

    /// Stops taking frames and asks the writer to finish the file (once).
    fn close(&self) {
        if self.open.swap(false, Ordering::SeqCst) {
            let _ = self.jobs.send(Job::Close { key: self.key });
        }
    }

    /// Waits until the writer has finished the file, at most `timeout`.
    fn wait_finished(&self, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        let mut done = lock(&self.finished);
        while done.is_none() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return;
            }
            done = self
                .finished_signal
                .wait_timeout(done, left)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    fn set_finished(&self, result: Result<(), String>) {
        *lock(&self.finished) = Some(result);
        self.finished_signal.notify_all();
    }
}

/// The sink side of a recording.
struct RecordingSink(Arc<Recording>);

impl SessionSink for RecordingSink {
    fn publish(&self, published: &Published, metrics: &Metrics) {
        let r = &self.0;
        if !r.open.load(Ordering::SeqCst) {
            return;
        }
        let bytes = published.frame.as_deref().map_or(0, payload_bytes)
            + published.uncertainty.as_ref().map_or(0, |u| u.u8.len())
            + 64 * published.update.tracks.len();
        if !r.queue.take(bytes) {
            if r.dropped.fetch_add(1, Ordering::SeqCst) == 0 {
                tracing::warn!(
                    session = %r.session,
                    "recording {}: the writer is behind; frames are left out (counted)",
                    r.path.display()
                );
            }
            metrics.publish_error();
            return;
        }
        let job = Job::Frame {
            key: r.key,
            update: published.update.clone(),
            uncertainty: published.uncertainty.clone(),
            frame: published.frame.clone(),
            bytes,
        };
        if r.jobs.send(job).is_err() {
            r.queue.give(bytes);
            r.dropped.fetch_add(1, Ordering::SeqCst);
            metrics.publish_error();
        }
    }

    fn close(&self) {
        self.0.close();
    }
}

impl Drop for RecordingSink {
    fn drop(&mut self) {
        self.0.close();
    }
}

/// A sink for a session whose recording could not be created (logged once).
struct NoSink;

impl SessionSink for NoSink {
    fn publish(&self, _: &Published, _: &Metrics) {}
}

/// Roughly how many bytes a frame's payload holds.
fn payload_bytes(frame: &Frame) -> usize {
    use crate::wire::message::Payload;
    match &frame.payload {
        Payload::Image(i) => i.data.len(),
        Payload::RawImage(r) => r.data.len(),
        Payload::Occupancy(o) => o.probability.len() * 4,
        Payload::Detections(d) => d.len() * 64,
        Payload::Samples(s) => s.iter().map(|d| d.len() * 64).sum(),
    }
}

enum Job {
    Open(Box<OpenJob>),
    Frame {
        key: u64,
        update: Arc<TrackUpdate>,
        uncertainty: Option<Arc<UncertaintyMap>>,
        frame: Option<Arc<Frame>>,
        bytes: usize,
    },
    Close {
        key: u64,
    },
    Stop,
}

struct OpenJob {
    recording: Arc<Recording>,
    file: File,
    metadata: BTreeMap<String, String>,
    snapshot: Option<Vec<u8>>,
    /// Channel topics: frames, tracks, uncertainty (occupancy sessions only).
    topics: (String, String, Option<String>),
    start_ns: u64,
}

fn unix_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// Creates `dir/<name>.mcap`, or `<name>-2.mcap`, `-3`, … when it exists: a recording never
/// overwrites another.
pub fn create_new_file(dir: &Path, name: &str) -> std::io::Result<(File, PathBuf)> {
    for n in 1..=10_000u32 {
        let path = match n {
            1 => dir.join(format!("{name}.mcap")),
            n => dir.join(format!("{name}-{n}.mcap")),
        };
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(f) => return Ok((f, path)),
            Err(e) if e.kind() == ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
    Err(std::io::Error::new(
        ErrorKind::AlreadyExists,
        format!("{name}.mcap and 10,000 numbered versions of it exist"),
    ))
}

impl Recorder {
    /// The recorder of a service with `[record]` settings (`None` without), its writer thread
    /// started. Add it to the registry's sinks when [`Recorder::every_session`].
    pub fn start(settings: &ServiceSettings) -> std::io::Result<Option<Arc<Recorder>>> {
        let Some(record) = &settings.record else {
            return Ok(None);
        };
        std::fs::create_dir_all(&record.dir)?;
        let absolute = |p: &Path| std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
        let defaults = &settings.sessions;
        let (default_variant, default_class) = match &defaults.particle {
            TrackerSettings::Particle {
                variant,
                default_class,
                ..
            } => (variant.section().to_string(), default_class.clone()),
            TrackerSettings::Occupancy(_) => ("particle".to_string(), String::new()),
        };
        let limits = &settings.limits;
        let shared: BTreeMap<String, String> = [
            ("platform", settings.platform.clone()),
            ("default_variant", default_variant),
            ("default_class", default_class),
            (
                "tracker_config",
                record
                    .tracker_config
                    .as_deref()
                    .map(|p| absolute(p).display().to_string())
                    .unwrap_or_default(),
            ),
            (
                "base_dir",
                absolute(&defaults.base_dir).display().to_string(),
            ),
            ("history_frames", defaults.history_frames.to_string()),
            ("max_classes", limits.max_classes.to_string()),
            ("max_detections", limits.max_detections.to_string()),
            ("max_samples", limits.max_samples.to_string()),
            ("max_image_pixels", limits.max_image_pixels.to_string()),
            ("tracker_version", env!("CARGO_PKG_VERSION").to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let context = Context {
            prefix: super::zenoh::prefix(&settings.platform),
            dir: record.dir.clone(),
            chunk_interval: Duration::from_secs_f64(record.chunk_interval_s),
            shared,
        };
        let (jobs, rx) = mpsc::channel();
        let queue = Arc::new(QueueBudget::default());
        let writer = {
            let (queue, interval) = (queue.clone(), context.chunk_interval);
            std::thread::Builder::new()
                .name("tracker-record".into())
                .spawn(move || {
                    // Background work: below the workers, so that compressing every session's
                    // chunk at once never delays a frame (the queue budget bounds the backlog).
                    super::registry::lower_priority(WRITER_NICE);
                    write_loop(rx, queue, interval)
                })?
        };
        Ok(Some(Arc::new(Recorder {
            context,
            every_session: record.every_session,
            jobs,
            queue,
            active: Mutex::new(HashMap::new()),
            next_key: AtomicU64::new(1),
            writer: Mutex::new(Some(writer)),
        })))
    }

    pub fn every_session(&self) -> bool {
        self.every_session
    }

    /// A new recording of the session `start` describes: its file created now (so that a
    /// failure is the caller's answer), written by the writer thread.
    fn begin(&self, start: &SessionStart<'_>) -> Result<Arc<Recording>, RecordError> {
        let (file, path) =
            create_new_file(&self.context.dir, start.id).map_err(|source| RecordError::Create {
                dir: self.context.dir.clone(),
                source,
            })?;
        let recording = Arc::new(Recording {
            key: self.next_key.fetch_add(1, Ordering::Relaxed),
            session: start.id.to_string(),
            path,
            open: AtomicBool::new(true),
            written: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            finished: Mutex::new(None),
            finished_signal: Condvar::new(),
            jobs: self.jobs.clone(),
            queue: self.queue.clone(),
        });
        let start_ns = unix_now_ns();
        let mut metadata = self.context.shared.clone();
        metadata.extend(
            [
                ("id", start.id.to_string()),
                ("mode", start.mode.as_str().to_string()),
                ("seed", start.seed.to_string()),
                (
                    "config_json",
                    serde_json::Value::Object(start.config.clone()).to_string(),
                ),
                ("start_unix_ns", start_ns.to_string()),
                ("resumed", start.resumed.is_some().to_string()),
            ]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v)),
        );
        let base = format!("{}/sessions/{}", self.context.prefix, start.id);
        let topics = (
            format!("{base}/{FRAMES_SUFFIX}"),
            format!("{base}/{TRACKS_SUFFIX}"),
            (start.mode == Mode::Occupancy).then(|| format!("{base}/{UNCERTAINTY_SUFFIX}")),
        );
        self.jobs
            .send(Job::Open(Box::new(OpenJob {
                recording: recording.clone(),
                file,
                metadata,
                snapshot: start.resumed.map(<[u8]>::to_vec),
                topics,
                start_ns,
            })))
            .map_err(|_| RecordError::Stopped)?;
        tracing::info!(session = %start.id, "recording to {}", recording.path.display());
        Ok(recording)
    }

    /// Starts recording a running session (`POST …/recording`), between two frames.
    pub fn start_session(&self, session: &Session) -> Result<RecordingInfo, RecordError> {
        let mut active = lock(&self.active);
        if active
            .get(&session.id)
            .is_some_and(|a| a.recording.open.load(Ordering::SeqCst))
        {
            return Err(RecordError::Active(session.id.clone()));
        }
        let mut made = None;
        let tap = session.attach(true, |start| {
            let recording = self.begin(start)?;
            made = Some(recording.clone());
            Ok::<Arc<dyn SessionSink>, RecordError>(Arc::new(RecordingSink(recording)))
        })?;
        let recording = made.ok_or(RecordError::Stopped)?;
        let info = recording.info();
        active.insert(
            session.id.clone(),
            Active {
                recording,
                tap: Some(tap),
            },
        );
        Ok(info)
    }

    /// Stops a session's recording (`DELETE …/recording`) and waits for its file to be
    /// finished.
    pub fn stop_session(&self, session: &Session) -> Result<RecordingInfo, RecordError> {
        let taken = {
            let mut active = lock(&self.active);
            match active.get(&session.id) {
                Some(a) if a.recording.open.load(Ordering::SeqCst) => active.remove(&session.id),
                _ => None,
            }
        };
        let Some(Active { recording, tap }) = taken else {
            return Err(RecordError::NotRecording(session.id.clone()));
        };
        match tap {
            Some(tap) => {
                session.detach(tap);
            }
            None => recording.close(),
        }
        recording.wait_finished(FINISH_TIMEOUT);
        Ok(recording.info())
    }

    /// The session's open recording, if any.
    pub fn status(&self, id: &str) -> Option<RecordingInfo> {
        lock(&self.active)
            .get(id)
            .filter(|a| a.recording.open.load(Ordering::SeqCst))
            .map(|a| a.recording.info())
    }

    /// Finishes every file still open and stops the writer (after the sessions are closed,
    /// at shutdown).
    pub fn stop(&self) {
        for a in lock(&self.active).values() {
            a.recording.close();
        }
        let _ = self.jobs.send(Job::Stop);
        if let Some(writer) = lock(&self.writer).take() {
            let _ = writer.join();
        }
    }
}

impl Sink for Recorder {
    fn open(&self, start: &SessionStart<'_>) -> Box<dyn SessionSink> {
        if !self.every_session {
            return Box::new(NoSink);
        }
        match self.begin(start) {
            Ok(recording) => {
                lock(&self.active).insert(
                    start.id.to_string(),
                    Active {
                        recording: recording.clone(),
                        tap: None,
                    },
                );
                Box::new(RecordingSink(recording))
            }
            Err(e) => {
                tracing::error!(session = %start.id, "not recorded: {e}");
                Box::new(NoSink)
            }
        }
    }

    fn wants_frames(&self) -> bool {
        self.every_session
    }
}

/// One open file on the writer thread.
struct FileWriter {
    recording: Arc<Recording>,
    mcap: mcap::Writer<BufWriter<File>>,
    frames: u16,
    tracks: u16,
    uncertainty: Option<u16>,
    /// Messages since the last finished chunk.
    dirty: bool,
}

impl FileWriter {
    fn open(job: OpenJob) -> Result<FileWriter, (Arc<Recording>, String)> {
        let OpenJob {
            recording,
            file,
            metadata,
            snapshot,
            topics,
            start_ns,
        } = job;
        let made = (|| -> mcap::McapResult<FileWriter> {
            let options = mcap::WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                // Compression on this thread: a pool per file would be 64 pools for 64 sessions.
                .compression_threads(0)
                .chunk_size(Some(CHUNK_BYTES))
                .library(format!("tracker {}", env!("CARGO_PKG_VERSION")));
            let mut mcap = options.create(BufWriter::new(file))?;
            // First, outside any chunk: a truncated file still says what it holds.
            mcap.write_metadata(&mcap::records::Metadata {
                name: SESSION_METADATA.to_string(),
                metadata,
            })?;
            if let Some(bytes) = snapshot {
                mcap.attach(&mcap::Attachment {
                    log_time: start_ns,
                    create_time: start_ns,
                    name: SNAPSHOT_ATTACHMENT.to_string(),
                    media_type: SNAPSHOT_MEDIA_TYPE.to_string(),
                    data: bytes.into(),
                })?;
            }
            let schema = |mcap: &mut mcap::Writer<_>, name: &str| {
                mcap.add_schema(name, PROTOBUF, pb::FILE_DESCRIPTOR_SET)
            };
            let none = BTreeMap::new();
            let frame_schema = schema(&mut mcap, encoding::FRAME_SCHEMA)?;
            let frames = mcap.add_channel(frame_schema, &topics.0, PROTOBUF, &none)?;
            let track_schema = schema(&mut mcap, encoding::TRACK_UPDATE_SCHEMA)?;
            let tracks = mcap.add_channel(track_schema, &topics.1, PROTOBUF, &none)?;
            let uncertainty = match &topics.2 {
                Some(topic) => {
                    let s = schema(&mut mcap, encoding::UNCERTAINTY_SCHEMA)?;
                    Some(mcap.add_channel(s, topic, PROTOBUF, &none)?)
                }
                None => None,
            };
            mcap.flush()?;
            Ok(FileWriter {
                recording: recording.clone(),
                mcap,
                frames,
                tracks,
                uncertainty,
                dirty: false,
            })
        })();
        made.map_err(|e| (recording, e.to_string()))
    }

    fn write(
        &mut self,
        update: &TrackUpdate,
        uncertainty: Option<&UncertaintyMap>,
        frame: Option<&Frame>,
    ) -> mcap::McapResult<()> {
        let header = |channel_id| mcap::records::MessageHeader {
            channel_id,
            // MCAP sequences are u32: the low bits of the session's sequence number.
            sequence: update.sequence as u32,
            log_time: update.timestamp_ns,
            publish_time: update.timestamp_ns,
        };
        if let Some(frame) = frame {
            let bytes = pb::Frame::from(frame).encode_to_vec();
            self.mcap
                .write_to_known_channel(&header(self.frames), &bytes)?;
        }
        let bytes = pb::TrackUpdate::from(update).encode_to_vec();
        self.mcap
            .write_to_known_channel(&header(self.tracks), &bytes)?;
        if let (Some(channel), Some(map)) = (self.uncertainty, uncertainty) {
            let bytes = map.to_pb(false).encode_to_vec();
            self.mcap.write_to_known_channel(&header(channel), &bytes)?;
        }
        self.dirty = true;
        self.recording.written.fetch_add(1, Ordering::SeqCst);
        Ok(())
    }

    /// Finishes the open chunk and hands the bytes to the OS.
    fn flush(&mut self) -> mcap::McapResult<()> {
        if self.dirty {
            self.mcap.flush()?;
            self.dirty = false;
        }
        Ok(())
    }

    fn finish(mut self) -> Result<(), String> {
        let r = &self.recording;
        let end: BTreeMap<String, String> = [
            ("frames_recorded", r.written.load(Ordering::SeqCst)),
            ("frames_dropped", r.dropped.load(Ordering::SeqCst)),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        self.mcap
            .write_metadata(&mcap::records::Metadata {
                name: END_METADATA.to_string(),
                metadata: end,
            })
            .and_then(|()| self.mcap.finish().map(|_| ()))
            .map_err(|e| e.to_string())?;
        Ok(())
    }
}

/// The writer thread's nice value: above the workers' (10), below nothing that serves frames.
const WRITER_NICE: i32 = 15;

/// The writer thread: opens, writes and finishes files; every `interval`, finishes the open
/// chunk of each file that has new messages.
fn write_loop(rx: mpsc::Receiver<Job>, queue: Arc<QueueBudget>, interval: Duration) {
    let mut files: HashMap<u64, FileWriter> = HashMap::new();
    let mut last_flush = Instant::now();
    let fail = |files: &mut HashMap<u64, FileWriter>, key: u64, e: String| {
        if let Some(w) = files.remove(&key) {
            tracing::error!(
                session = %w.recording.session,
                "recording {} failed: {e}",
                w.recording.path.display()
            );
            w.recording.open.store(false, Ordering::SeqCst);
            w.recording.set_finished(Err(e));
            // Dropping the writer tries to finish the file; whatever was written stays.
        }
    };
    loop {
        let wait = interval.saturating_sub(last_flush.elapsed());
        match rx.recv_timeout(wait) {
            Ok(Job::Open(job)) => {
                let key = job.recording.key;
                match FileWriter::open(*job) {
                    Ok(w) => {
                        files.insert(key, w);
                    }
                    Err((recording, e)) => {
                        tracing::error!(
                            session = %recording.session,
                            "cannot start the recording {}: {e}",
                            recording.path.display()
                        );
                        recording.open.store(false, Ordering::SeqCst);
                        recording.set_finished(Err(e));
                    }
                }
            }
            Ok(Job::Frame {
                key,
                update,
                uncertainty,
                frame,
                bytes,
            }) => {
                queue.give(bytes);
                if let Some(w) = files.get_mut(&key) {
                    if let Err(e) = w.write(&update, uncertainty.as_deref(), frame.as_deref()) {
                        fail(&mut files, key, e.to_string());
                    }
                }
            }
            Ok(Job::Close { key }) => {
                if let Some(w) = files.remove(&key) {
                    let recording = w.recording.clone();
                    let result = w.finish();
                    match &result {
                        Ok(()) => tracing::info!(
                            session = %recording.session,
                            frames = recording.written.load(Ordering::SeqCst),
                            dropped = recording.dropped.load(Ordering::SeqCst),
                            "recording {} finished",
                            recording.path.display()
                        ),
                        Err(e) => tracing::error!(
                            session = %recording.session,
                            "cannot finish the recording {}: {e}",
                            recording.path.display()
                        ),
                    }
                    recording.set_finished(result);
                }
            }
            Ok(Job::Stop) | Err(mpsc::RecvTimeoutError::Disconnected) => break,
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
        if last_flush.elapsed() >= interval {
            let keys: Vec<u64> = files.keys().copied().collect();
            for key in keys {
                let flushed = files.get_mut(&key).map(FileWriter::flush);
                if let Some(Err(e)) = flushed {
                    fail(&mut files, key, e.to_string());
                }
            }
            last_flush = Instant::now();
        }
    }
    // Stopped: finish whatever is still open (Close jobs sent before Stop were handled).
    for (_, w) in files.drain() {
        let recording = w.recording.clone();
        recording.set_finished(w.finish());
    }
}
