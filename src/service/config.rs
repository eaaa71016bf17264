//! The service's configuration: a TOML or JSON5 file (`configs/service.toml` lists every key
//! with its default), then flags on top, validated once at start-up.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

use super::session::{settings_from_json, SettingsError};
use crate::formats::config::{self as occupancy_config, ConfigFileError};
use crate::formats::particle::{self, ParticleFileError, Variant};
use crate::pipeline::TrackerSettings;
use crate::wire::convert::FrameLimits;
use crate::wire::message::Mode;

#[derive(Debug, Error)]
pub enum ServiceConfigError {
    #[error("cannot read {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {message}", path.display())]
    Syntax { path: PathBuf, message: String },
    #[error("{}: {message}", path.display())]
    Value { path: PathBuf, message: String },
    #[error("{}: sessions.tracker_config: {source}", path.display())]
    TrackerConfig {
        path: PathBuf,
        #[source]
        source: Box<TrackerConfigError>,
    },
}

#[derive(Debug, Error)]
pub enum TrackerConfigError {
    #[error(transparent)]
    Particle(#[from] ParticleFileError),
    #[error(transparent)]
    Occupancy(#[from] ConfigFileError),
    #[error(transparent)]
    Settings(#[from] SettingsError),
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    platform: Option<String>,
    replica: Option<String>,
    http: Option<HttpSection>,
    zenoh: Option<ZenohSection>,
    sessions: Option<SessionsSection>,
    limits: Option<LimitsSection>,
    state: Option<StateSection>,
    foxglove: Option<FoxgloveSection>,
    record: Option<RecordSection>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FoxgloveSection {
    listen: Option<String>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RecordSection {
    dir: Option<PathBuf>,
    every_session: Option<bool>,
    chunk_interval_s: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct StateSection {
    dir: Option<PathBuf>,
    snapshot_every_frames: Option<u64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct HttpSection {
    listen: Option<String>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ZenohSection {
    mode: Option<String>,
    listen: Option<Vec<String>>,
    connect: Option<Vec<String>>,
    multicast_scouting: Option<bool>,
    config_file: Option<PathBuf>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct SessionsSection {
    auto_create: Option<bool>,
    default_mode: Option<Mode>,
    tracker_config: Option<PathBuf>,
    default_variant: Option<String>,
    default_class: Option<String>,
    max_sessions: Option<usize>,
    idle_timeout_s: Option<f64>,
    queue_frames: Option<usize>,
    queue_policy: Option<QueuePolicy>,
    history_frames: Option<usize>,
    workers: Option<usize>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct LimitsSection {
    max_frame_bytes: Option<usize>,
    max_image_pixels: Option<u64>,
    max_detections: Option<usize>,
    max_samples: Option<usize>,
    max_classes: Option<usize>,
}

/// What a full session queue does with one more frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QueuePolicy {
    /// Drop the oldest queued frame (real-time input: the newest frame matters most).
    LatestWins,
    /// Refuse the new frame (HTTP 429; a dropped sample on Zenoh).
    Reject,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ZenohMode {
    Peer,
    Client,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ZenohSettings {
    pub mode: ZenohMode,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub multicast_scouting: bool,
    /// A Zenoh JSON5 config read first; the keys above go on top.
    pub config_file: Option<PathBuf>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct SessionDefaults {
    pub auto_create: bool,
    pub mode: Mode,
    /// Settings of sessions created without a config, by mode.
    pub particle: TrackerSettings,
    pub occupancy: TrackerSettings,
    pub max_sessions: usize,
    pub idle_timeout_s: f64,
    pub queue_frames: usize,
    pub queue_policy: QueuePolicy,
    pub history_frames: usize,
    /// Threads that run the trackers, shared by all sessions in turn.
    pub workers: usize,
    /// Folder that session configs' calibration file names are relative to.
    pub base_dir: PathBuf,
}

impl SessionDefaults {
    pub fn settings(&self, mode: Mode) -> &TrackerSettings {
        match mode {
            Mode::Particle => &self.particle,
            Mode::Occupancy => &self.occupancy,
        }
    }
}

/// Where sessions are kept across restarts (`[state]`, `--state-dir`).
#[derive(Clone, Debug, PartialEq)]
pub struct StateSettings {
    pub dir: PathBuf,
    /// A snapshot of a session every this many frames through its pipeline.
    pub snapshot_every_frames: u64,
}

/// Where and how sessions are recorded as MCAP files (`[record]`, `--record`).
#[derive(Clone, Debug, PartialEq)]
pub struct RecordSettings {
    pub dir: PathBuf,
    /// Every session from its start (else only those started by `POST …/recording`).
    pub every_session: bool,
    /// A recording's open chunk is finished (and written out) at least this often, so a
    /// killed service loses at most about this much of it.
    pub chunk_interval_s: f64,
    /// The tracker config file of sessions without a config (`sessions.tracker_config`), so
    /// that a recording names where its defaults came from.
    pub tracker_config: Option<PathBuf>,
}

/// The validated configuration of a running service.
#[derive(Clone, Debug, PartialEq)]
pub struct ServiceSettings {
    pub platform: String,
    pub replica: String,
    pub http: SocketAddr,
    pub zenoh: ZenohSettings,
    pub sessions: SessionDefaults,
    pub max_frame_bytes: usize,
    pub limits: FrameLimits,
    /// `None`: sessions live in memory only.
    pub state: Option<StateSettings>,
    /// Where the Foxglove WebSocket server listens (`[foxglove] listen`, `--foxglove`);
    /// `None`: no server.
    pub foxglove: Option<SocketAddr>,
    /// `None`: nothing is recorded (`POST …/recording` is refused: there is no folder).
    pub record: Option<RecordSettings>,
}

/// Flags of `tracker serve` that override the file.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Overrides {
    pub http: Option<SocketAddr>,
    pub zenoh_listen: Vec<String>,
    pub zenoh_connect: Vec<String>,
    pub zenoh_mode: Option<ZenohMode>,
    pub platform: Option<String>,
    pub state_dir: Option<PathBuf>,
    pub foxglove: Option<SocketAddr>,
    pub record_dir: Option<PathBuf>,
}

/// A name usable as one key-expression chunk: snake_case-safe, no wildcards or separators
/// (the OpenAPI pattern `^[A-Za-z0-9_.-]*[A-Za-z0-9_-][A-Za-z0-9_.-]*$`, at most 64 bytes).
pub fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
        // Not only dots: `.` and `..` are no names, and the OpenAPI pattern says the same.
        && name.bytes().any(|b| b != b'.')
}

fn parse_file(text: &str, path: &Path) -> Result<File, ServiceConfigError> {
    let syntax = |message: String| ServiceConfigError::Syntax {
        path: path.to_path_buf(),
        message,
    };
    if path
        .extension()
        .is_some_and(|e| e == "json5" || e == "json")
    {
        json5::from_str(text).map_err(|e| syntax(e.to_string()))
    } else {
        toml::from_str(text).map_err(|e| syntax(e.to_string()))
    }
}

/// Reads `path` (or takes the built-in defaults) and applies the flags.
pub fn load(
    path: Option<&Path>,
    overrides: Overrides,
) -> Result<ServiceSettings, ServiceConfigError> {
    let (file, label, base_dir) = match path {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|source| ServiceConfigError::Io {
                path: path.to_path_buf(),
                source,
            })?;
            let base = path.parent().unwrap_or(Path::new(".")).to_path_buf();
            (parse_file(&text, path)?, path.to_path_buf(), base)
        }
        None => (
            File::default(),
            PathBuf::from("<built-in defaults>"),
            PathBuf::from("."),
        ),
    };
    resolve(file, &label, &base_dir, overrides)
}

/// Parses a config file's text (TOML, or JSON5 when `path` ends in `.json5`).
pub fn parse(
    text: &str,
    path: &Path,
    overrides: Overrides,
) -> Result<ServiceSettings, ServiceConfigError> {
    let base = path.parent().unwrap_or(Path::new(".")).to_path_buf();
    resolve(parse_file(text, path)?, path, &base, overrides)
}

fn resolve(
    file: File,
    path: &Path,
    base_dir: &Path,
    overrides: Overrides,
) -> Result<ServiceSettings, ServiceConfigError> {
    let value = |message: String| ServiceConfigError::Value {
        path: path.to_path_buf(),
        message,
    };
    let platform = overrides
        .platform
        .or(file.platform)
        .unwrap_or_else(|| "default".into());
    if !valid_name(&platform) {
        return Err(value(format!(
            "platform \"{platform}\" must be 1-64 letters, digits, '_', '-' or '.'"
        )));
    }
    let replica = match file.replica.filter(|r| !r.is_empty()) {
        Some(r) => r,
        None => format!(
            "{}-{}",
            std::fs::read_to_string("/etc/hostname")
                .ok()
                .map(|h| h.trim().to_string())
                .filter(|h| valid_name(h))
                .unwrap_or_else(|| "host".into()),
            std::process::id()
        ),
    };
    if !valid_name(&replica) {
        return Err(value(format!(
            "replica \"{replica}\" must be 1-64 letters, digits, '_', '-' or '.'"
        )));
    }
    let http = match overrides.http {
        Some(a) => a,
        None => file
            .http
            .and_then(|h| h.listen)
            .unwrap_or_else(|| "127.0.0.1:8080".into())
            .parse()
            .map_err(|e| value(format!("http.listen: {e}")))?,
    };
    let z = file.zenoh.unwrap_or_default();
    let mode = match (overrides.zenoh_mode, z.mode.as_deref()) {
        (Some(m), _) => m,
        (None, None | Some("peer")) => ZenohMode::Peer,
        (None, Some("client")) => ZenohMode::Client,
        (None, Some(other)) => {
            return Err(value(format!(
                "zenoh.mode must be \"peer\" or \"client\", got \"{other}\""
            )))
        }
    };
    let listen = if overrides.zenoh_listen.is_empty() {
        z.listen.unwrap_or_else(|| match mode {
            ZenohMode::Peer => vec!["tcp/127.0.0.1:7447".into()],
            ZenohMode::Client => Vec::new(),
        })
    } else {
        overrides.zenoh_listen
    };
    let connect = if overrides.zenoh_connect.is_empty() {
        z.connect.unwrap_or_default()
    } else {
        overrides.zenoh_connect
    };
    for endpoint in listen.iter().chain(&connect) {
        if !endpoint.contains('/') {
            return Err(value(format!(
                "zenoh endpoint \"{endpoint}\" must look like tcp/127.0.0.1:7447"
            )));
        }
    }
    if mode == ZenohMode::Client && connect.is_empty() {
        return Err(value(
            "zenoh.mode = \"client\" needs zenoh.connect endpoints (a router to connect to)".into(),
        ));
    }
    let zenoh = ZenohSettings {
        mode,
        listen,
        connect,
        multicast_scouting: z.multicast_scouting.unwrap_or(false),
        config_file: z.config_file.map(|p| base_dir.join(p)),
    };

    let s = file.sessions.unwrap_or_default();
    let default_class = s.default_class.unwrap_or_else(|| "car".into());
    if default_class.is_empty() || default_class.len() > 64 {
        return Err(value("sessions.default_class must be 1-64 bytes".into()));
    }
    let variant = match s.default_variant.as_deref() {
        None | Some("particle") => Variant::Particle,
        Some("baseline") => Variant::Baseline,
        Some(other) => {
            return Err(value(format!(
                "sessions.default_variant must be \"particle\" or \"baseline\", got \"{other}\""
            )))
        }
    };
    let tracker_error = |source: TrackerConfigError| ServiceConfigError::TrackerConfig {
        path: path.to_path_buf(),
        source: Box::new(source),
    };
    let tracker_config = s
        .tracker_config
        .filter(|p| !p.as_os_str().is_empty())
        .map(|file| base_dir.join(file));
    let (particle, occupancy) = match tracker_config.clone() {
        Some(file) => {
            let particle = particle::read(&file, variant).map_err(|e| tracker_error(e.into()))?;
            let occupancy =
                occupancy_config::read_occupancy(&file).map_err(|e| tracker_error(e.into()))?;
            (
                TrackerSettings::Particle {
                    settings: Box::new(particle),
                    variant,
                    default_class: default_class.clone(),
                },
                TrackerSettings::Occupancy(occupancy),
            )
        }
        None => {
            let mut config = serde_json::Map::new();
            config.insert(
                "variant".into(),
                serde_json::Value::String(variant.section().into()),
            );
            let particle = settings_from_json(Mode::Particle, &config, base_dir, &default_class)
                .map_err(|e| tracker_error(e.into()))?;
            let occupancy =
                settings_from_json(Mode::Occupancy, &serde_json::Map::new(), base_dir, "")
                    .map_err(|e| tracker_error(e.into()))?;
            (particle, occupancy)
        }
    };
    let positive = |name: &str, v: usize| {
        if v == 0 {
            Err(value(format!("{name} must be at least 1")))
        } else {
            Ok(v)
        }
    };
    let idle_timeout_s = s.idle_timeout_s.unwrap_or(600.0);
    if !(idle_timeout_s > 0.0 && idle_timeout_s.is_finite()) {
        return Err(value(format!(
            "sessions.idle_timeout_s must be positive and finite, got {idle_timeout_s}"
        )));
    }
    let sessions = SessionDefaults {
        auto_create: s.auto_create.unwrap_or(true),
        mode: s.default_mode.unwrap_or(Mode::Particle),
        particle,
        occupancy,
        max_sessions: positive("sessions.max_sessions", s.max_sessions.unwrap_or(256))?,
        idle_timeout_s,
        queue_frames: positive("sessions.queue_frames", s.queue_frames.unwrap_or(4))?,
        queue_policy: s.queue_policy.unwrap_or(QueuePolicy::LatestWins),
        history_frames: positive("sessions.history_frames", s.history_frames.unwrap_or(2_000))?,
        workers: match s.workers.unwrap_or(0) {
            0 => std::thread::available_parallelism().map_or(2, usize::from),
            n => n,
        },
        base_dir: base_dir.to_path_buf(),
    };
    let st = file.state.unwrap_or_default();
    let every = st.snapshot_every_frames.unwrap_or(30);
    if every == 0 {
        return Err(value(
            "state.snapshot_every_frames must be at least 1".into(),
        ));
    }
    let state = match overrides.state_dir {
        Some(dir) => Some(dir),
        None => st
            .dir
            .filter(|d| !d.as_os_str().is_empty())
            .map(|d| base_dir.join(d)),
    }
    .map(|dir| StateSettings {
        dir,
        snapshot_every_frames: every,
    });
    let foxglove = match overrides.foxglove {
        Some(addr) => Some(addr),
        None => file
            .foxglove
            .and_then(|f| f.listen)
            .filter(|l| !l.is_empty())
            .map(|l| {
                l.parse()
                    .map_err(|e| value(format!("foxglove.listen: {e}")))
            })
            .transpose()?,
    };
    let r = file.record.unwrap_or_default();
    let chunk_interval_s = r.chunk_interval_s.unwrap_or(1.0);
    if !(chunk_interval_s > 0.0 && chunk_interval_s.is_finite()) {
        return Err(value(format!(
            "record.chunk_interval_s must be positive and finite, got {chunk_interval_s}"
        )));
    }
    let record = match overrides.record_dir {
        Some(dir) => Some(dir),
        None => r
            .dir
            .filter(|d| !d.as_os_str().is_empty())
            .map(|d| base_dir.join(d)),
    }
    .map(|dir| RecordSettings {
        dir,
        every_session: r.every_session.unwrap_or(true),
        chunk_interval_s,
        tracker_config,
    });
    let l = file.limits.unwrap_or_default();
    let limits = FrameLimits {
        max_image_pixels: l.max_image_pixels.unwrap_or(1 << 24).max(1),
        max_detections: positive("limits.max_detections", l.max_detections.unwrap_or(4096))?,
        max_samples: positive("limits.max_samples", l.max_samples.unwrap_or(64))?,
        max_classes: positive("limits.max_classes", l.max_classes.unwrap_or(16))?,
    };
    Ok(ServiceSettings {
        platform,
        replica,
        http,
        zenoh,
        sessions,
        max_frame_bytes: positive(
            "limits.max_frame_bytes",
            l.max_frame_bytes.unwrap_or(16 << 20),
        )?,
        limits,
        state,
        foxglove,
        record,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_file_gives_the_built_in_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/service.toml");
        let shipped = load(Some(&path), Overrides::default()).unwrap();
        let builtin = load(None, Overrides::default()).unwrap();
        let strip = |mut s: ServiceSettings| {
            s.sessions.base_dir = PathBuf::new();
            s
        };
        assert_eq!(strip(shipped), strip(builtin));
    }

    #[test]
    fn flags_override_the_file_and_json5_works() {
        let text = r#"{ platform: "taxi_1", zenoh: { mode: "client", connect: ["tcp/10.0.0.1:7447"] },
                       http: { listen: "127.0.0.1:9000" } }"#;
        let s = parse(
            text,
            Path::new("s.json5"),
            Overrides {
                http: Some("127.0.0.1:9001".parse().unwrap()),
                platform: Some("taxi_2".into()),
                ..Overrides::default()
            },
        )
        .unwrap();
        assert_eq!(s.platform, "taxi_2");
        assert_eq!(s.http.port(), 9001);
        assert_eq!(s.zenoh.mode, ZenohMode::Client);
        assert!(s.zenoh.listen.is_empty());
    }

    #[test]
    fn bad_files_name_the_key() {
        let bad = |text: &str| {
            parse(text, Path::new("s.toml"), Overrides::default())
                .unwrap_err()
                .to_string()
        };
        assert!(bad("platform = \"a/b\"").contains("platform"));
        assert!(bad("[zenoh]\nmode = \"router\"").contains("zenoh.mode"));
        assert!(bad("[zenoh]\nmode = \"client\"").contains("connect"));
        assert!(bad("[sessions]\nqueue_frames = 0").contains("queue_frames"));
        assert!(bad("[sessions]\nqueue_policy = \"drop_all\"").contains("queue_policy"));
        assert!(bad("[http]\nlisten = \"nowhere\"").contains("http.listen"));
        assert!(bad("[sessions]\ntracker_config = \"missing.toml\"").contains("missing.toml"));
        assert!(bad("colour = 1").contains("colour"));
        assert!(bad("[state]\nsnapshot_every_frames = 0").contains("snapshot_every_frames"));
        assert!(bad("[foxglove]\nlisten = \"8765\"").contains("foxglove.listen"));
    }
}
