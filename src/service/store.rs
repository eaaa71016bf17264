//! Where session snapshots live ([`SnapshotStore`]: a directory now, a shared store for
//! several replicas later) and the thread that writes them ([`Snapshots`]), so that no frame
//! ever waits on a disk.

use std::collections::HashMap;
use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

use super::config::valid_name;
use super::metrics::Metrics;
use super::snapshot::{self, SessionSnapshot};

/// A place that keeps one snapshot per session id.
pub trait SnapshotStore: Send + Sync {
    /// Replaces the session's snapshot with `bytes`, atomically: a reader sees the old bytes or
    /// the new ones, whole, even across a crash.
    fn put(&self, session: &str, bytes: &[u8]) -> io::Result<()>;
    /// Forgets the session (absent already is fine).
    fn delete(&self, session: &str) -> io::Result<()>;
    /// Every stored entry: its name (the session id, if the store's naming holds) and its
    /// bytes, or why they could not be read.
    fn list(&self) -> io::Result<Vec<(String, io::Result<Vec<u8>>)>>;
    /// Moves an entry that cannot be restored out of the way; returns where it went.
    fn reject(&self, name: &str) -> io::Result<String>;
}

/// A directory: `<session id>.snap` per session; rejected files go to `rejected/`.
pub struct DirStore {
    dir: PathBuf,
}

const SUFFIX: &str = ".snap";
const TEMP_SUFFIX: &str = ".snap.tmp";

impl DirStore {
    /// Opens (and creates) `dir`. Temporary files a crash left behind are removed.
    pub fn open(dir: &Path) -> io::Result<Self> {
        fs::create_dir_all(dir)?;
        for entry in fs::read_dir(dir)? {
            let entry = entry?;
            if entry.file_name().to_string_lossy().ends_with(TEMP_SUFFIX) {
                fs::remove_file(entry.path())?;
            }
        }
        Ok(DirStore {
            dir: dir.to_path_buf(),
        })
    }

    fn path(&self, session: &str) -> PathBuf {
        self.dir.join(format!("{session}{SUFFIX}"))
    }

    fn sync_dir(&self) -> io::Result<()> {
        File::open(&self.dir)?.sync_all()
    }
}

impl SnapshotStore for DirStore {
    fn put(&self, session: &str, bytes: &[u8]) -> io::Result<()> {
        // Session ids are checked names (no separators): safe as file names.
        debug_assert!(valid_name(session));
        let temp = self.dir.join(format!(".{session}{TEMP_SUFFIX}"));
        {
            let mut file = File::create(&temp)?;
            file.write_all(bytes)?;
            file.sync_all()?;
        }
        fs::rename(&temp, self.path(session))?;
        self.sync_dir()
    }

    fn delete(&self, session: &str) -> io::Result<()> {
        match fs::remove_file(self.path(session)) {
            Ok(()) => self.sync_dir(),
            Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(e),
        }
    }

    fn list(&self) -> io::Result<Vec<(String, io::Result<Vec<u8>>)>> {
        let mut out = Vec::new();
        for entry in fs::read_dir(&self.dir)? {
            let entry = entry?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let Some(id) = name.strip_suffix(SUFFIX) else {
                continue;
            };
            if name.starts_with('.') || !entry.file_type()?.is_file() {
                continue;
            }
            out.push((id.to_string(), fs::read(entry.path())));
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(out)
    }

    fn reject(&self, name: &str) -> io::Result<String> {
        let aside = self.dir.join("rejected");
        fs::create_dir_all(&aside)?;
        let stamp = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_millis());
        let to = aside.join(format!("{name}{SUFFIX}.{stamp}"));
        fs::rename(self.path(name), &to)?;
        self.sync_dir()?;
        Ok(to.display().to_string())
    }
}

/// The writer's nice value: the lowest priority, below the workers (10), so that encoding and
/// writing snapshots takes only CPU time that frames do not need.
const WRITER_NICE: i32 = 19;

/// The last frame a session's newest written snapshot includes (what a restart would restore).
#[derive(Debug, Default)]
pub struct Written(AtomicU64);

impl Written {
    pub fn get(&self) -> Option<u64> {
        self.0.load(Ordering::Acquire).checked_sub(1)
    }

    pub fn set(&self, sequence: Option<u64>) {
        self.0.store(
            sequence.map_or(0, |s| s.saturating_add(1)),
            Ordering::Release,
        );
    }
}

/// What the writer does next for one session: the newest request wins.
enum Op {
    /// Write the snapshot, then record its `last_sequence` in the session's [`Written`].
    Save(Box<SessionSnapshot>, Arc<Written>),
    Remove,
}

#[derive(Default)]
struct Pending {
    ops: HashMap<String, Op>,
    /// The writer is between taking ops and finishing them.
    busy: bool,
    stopped: bool,
}

/// The snapshot writer: sessions hand it their state (a copy, taken between two frames) and
/// go on; one thread encodes and writes. Requests for one session that wait are coalesced
/// (only the newest is written), so a slow disk costs snapshot freshness, never frame time.
pub struct Snapshots {
    store: Arc<dyn SnapshotStore>,
    /// A snapshot every this many frames through a session's pipeline.
    pub every_frames: u64,
    pending: Mutex<Pending>,
    wake: Condvar,
    done: Condvar,
    metrics: Arc<Metrics>,
}

fn lock(m: &Mutex<Pending>) -> MutexGuard<'_, Pending> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Snapshots {
    /// Starts the writer thread.
    pub fn start(
        store: Arc<dyn SnapshotStore>,
        every_frames: u64,
        metrics: Arc<Metrics>,
    ) -> Arc<Self> {
        let snapshots = Arc::new(Snapshots {
            store,
            every_frames: every_frames.max(1),
            pending: Mutex::new(Pending::default()),
            wake: Condvar::new(),
            done: Condvar::new(),
            metrics,
        });
        let writer = snapshots.clone();
        std::thread::Builder::new()
            .name("tracker-snapshots".into())
            .spawn(move || {
                super::registry::lower_priority(WRITER_NICE);
                writer.run()
            })
            .expect("spawning the snapshot writer");
        snapshots
    }

    pub fn store(&self) -> &Arc<dyn SnapshotStore> {
        &self.store
    }

    /// Queues a save of `snapshot`, unless `closed` says the session is gone (checked under
    /// the writer's lock, so a save never lands after the session's removal).
    pub fn save(
        &self,
        snapshot: SessionSnapshot,
        written: &Arc<Written>,
        closed: impl Fn() -> bool,
    ) {
        let mut p = lock(&self.pending);
        if p.stopped || closed() {
            return;
        }
        let replaced = p.ops.insert(
            snapshot.id.clone(),
            Op::Save(Box::new(snapshot), written.clone()),
        );
        if matches!(replaced, Some(Op::Save(..))) {
            // The writer has not kept up: the older snapshot is never written.
            self.metrics.snapshot_superseded();
        }
        self.wake.notify_one();
    }

    /// Queues the removal of the session's snapshot (the session was deleted or expired).
    pub fn remove(&self, session: &str) {
        let mut p = lock(&self.pending);
        p.ops.insert(session.to_string(), Op::Remove);
        self.wake.notify_one();
    }

    /// Waits until everything queued so far is written, then stops the writer.
    pub fn flush_and_stop(&self) {
        let mut p = lock(&self.pending);
        while !p.ops.is_empty() || p.busy {
            p = self.done.wait(p).unwrap_or_else(|e| e.into_inner());
        }
        p.stopped = true;
        self.wake.notify_all();
    }

    fn run(&self) {
        loop {
            let ops = {
                let mut p = lock(&self.pending);
                loop {
                    if !p.ops.is_empty() {
                        break;
                    }
                    if p.stopped {
                        return;
                    }
                    p = self.wake.wait(p).unwrap_or_else(|e| e.into_inner());
                }
                p.busy = true;
                std::mem::take(&mut p.ops)
            };
            for (session, op) in ops {
                self.apply(&session, op);
            }
            lock(&self.pending).busy = false;
            self.done.notify_all();
        }
    }

    fn apply(&self, session: &str, op: Op) {
        match op {
            Op::Save(snapshot, done) => {
                let started = Instant::now();
                let sequence = snapshot.last_sequence;
                let written = snapshot::encode(*snapshot)
                    .map_err(|e| e.to_string())
                    .and_then(|bytes| {
                        self.store
                            .put(session, &bytes)
                            .map(|()| bytes.len())
                            .map_err(|e| e.to_string())
                    });
                match written {
                    Ok(bytes) => {
                        done.set(sequence);
                        self.metrics.snapshot_written(bytes, started.elapsed());
                    }
                    Err(e) => {
                        tracing::warn!(session, "snapshot not written: {e}");
                        self.metrics.snapshot_failed();
                    }
                }
            }
            Op::Remove => {
                if let Err(e) = self.store.delete(session) {
                    tracing::warn!(session, "snapshot not removed: {e}");
                    self.metrics.snapshot_failed();
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dir_store_replaces_lists_rejects_and_deletes() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(".a.snap.tmp"), b"half").unwrap();
        let store = DirStore::open(dir.path()).unwrap();
        assert!(
            !dir.path().join(".a.snap.tmp").exists(),
            "crash leftovers go"
        );
        store.put("a", b"one").unwrap();
        store.put("a", b"two").unwrap();
        store.put("b.1", b"three").unwrap();
        std::fs::write(dir.path().join("notes.txt"), b"not a snapshot").unwrap();
        let listed: Vec<(String, Vec<u8>)> = store
            .list()
            .unwrap()
            .into_iter()
            .map(|(n, b)| (n, b.unwrap()))
            .collect();
        assert_eq!(
            listed,
            vec![
                ("a".into(), b"two".to_vec()),
                ("b.1".into(), b"three".to_vec())
            ]
        );
        let aside = store.reject("b.1").unwrap();
        assert!(aside.contains("rejected"), "{aside}");
        assert!(std::path::Path::new(&aside).exists());
        store.delete("a").unwrap();
        store.delete("a").unwrap();
        assert!(store.list().unwrap().is_empty());
    }
}
