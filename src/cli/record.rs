//! `tracker record`: any session's Zenoh traffic into an MCAP file, from outside the service.
//!
//! Subscribes to `--key` (e.g. `tracker/@v1/default/sessions/cam_1/**`) as a Zenoh peer of
//! `--zenoh` and writes every sample on a channel named after its key. Samples of the
//! tracker's protobuf messages (the encoding names the schema, or the key is a session's
//! `in/frames` with protobuf or unset encoding) go on a `protobuf` channel with the proto's
//! descriptor set; JSON samples on a schemaless `json` channel; anything else — and a sample
//! that does not decode as the schema it claims — as raw bytes on a schemaless channel whose
//! message encoding is the Zenoh encoding (nothing heard is lost, nothing undecodable is passed
//! off as protobuf). Chunks (zstd) are finished every second, so an interrupted recording
//! reads up to its last second. Runs until SIGINT/SIGTERM or `--duration-s`.

use std::collections::{BTreeMap, HashMap};
use std::fs::OpenOptions;
use std::io::BufWriter;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use prost::Message as _;
use serde::Serialize;

use crate::formats::mcap::{FRAMES_SUFFIX, PROTOBUF};
use crate::wire::{encoding, pb};

/// Name of the metadata record `tracker record` writes first (`endpoint`, `key`,
/// `start_unix_ns`).
pub const RECORDER_METADATA: &str = "tracker.recorder";
/// How often the open chunk is finished.
const CHUNK_INTERVAL: Duration = Duration::from_secs(1);

#[derive(Debug, Args)]
pub struct RecordArgs {
    /// Zenoh endpoint to connect to (the service's listener or a router), e.g. tcp/127.0.0.1:7447.
    #[arg(long)]
    pub zenoh: String,
    /// Key expression to record, e.g. `tracker/@v1/default/sessions/cam_1/**`.
    #[arg(long)]
    pub key: String,
    /// The MCAP file to write (refused if it exists).
    #[arg(long)]
    pub output: PathBuf,
    /// Stop after this many seconds (default: at SIGINT or SIGTERM).
    #[arg(long = "duration-s")]
    pub duration_s: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct RecordReport {
    pub output: String,
    pub samples: u64,
    /// Samples written as raw bytes: an unknown encoding, or bytes that do not decode as the
    /// schema their encoding names.
    pub raw_samples: u64,
    pub channels: usize,
    pub bytes: u64,
}

impl RecordReport {
    pub fn table(&self) -> String {
        format!(
            "{}: {} samples on {} channels ({} as raw bytes), {} bytes\n",
            self.output, self.samples, self.channels, self.raw_samples, self.bytes
        )
    }
}

/// How one sample is written.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
enum Kind {
    /// A tracker message: its schema name.
    Protobuf(&'static str),
    Json,
    /// Raw bytes, with the Zenoh encoding as the message encoding.
    Raw(String),
}

/// The schema a sample's encoding and key name, if it decodes as that schema.
fn kind_of(key: &str, encoding_text: &str, bytes: &[u8]) -> Kind {
    let (media, schema) = match encoding_text.split_once(';') {
        Some((m, s)) => (m, s),
        None => (encoding_text, ""),
    };
    let protobuf = matches!(
        media,
        "application/protobuf" | "application/x-protobuf" | "zenoh/bytes"
    );
    let named = match schema {
        s if s == encoding::FRAME_SCHEMA => Some(encoding::FRAME_SCHEMA),
        s if s == encoding::TRACK_UPDATE_SCHEMA => Some(encoding::TRACK_UPDATE_SCHEMA),
        s if s == encoding::UNCERTAINTY_SCHEMA => Some(encoding::UNCERTAINTY_SCHEMA),
        s if s == encoding::STREAM_SCHEMA => Some(encoding::STREAM_SCHEMA),
        _ if key.ends_with(&format!("/{FRAMES_SUFFIX}")) => Some(encoding::FRAME_SCHEMA),
        _ => None,
    };
    if media == "application/json" || media == "text/json" {
        return if serde_json::from_slice::<serde_json::Value>(bytes).is_ok() {
            Kind::Json
        } else {
            Kind::Raw(encoding_text.to_string())
        };
    }
    let decodes = |schema: &str| match schema {
        s if s == encoding::FRAME_SCHEMA => pb::Frame::decode(bytes).is_ok(),
        s if s == encoding::TRACK_UPDATE_SCHEMA => pb::TrackUpdate::decode(bytes).is_ok(),
        s if s == encoding::UNCERTAINTY_SCHEMA => pb::UncertaintyMap::decode(bytes).is_ok(),
        s if s == encoding::STREAM_SCHEMA => pb::StreamMessage::decode(bytes).is_ok(),
        _ => false,
    };
    match named {
        Some(schema) if protobuf && decodes(schema) => Kind::Protobuf(schema),
        _ => Kind::Raw(encoding_text.to_string()),
    }
}

fn unix_now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

pub fn run(args: &RecordArgs) -> Result<RecordReport> {
    if let Some(d) = args.duration_s {
        if !(d > 0.0 && d.is_finite()) {
            bail!("--duration-s must be positive");
        }
    }
    let key = zenoh::key_expr::KeyExpr::try_from(args.key.clone())
        .map_err(|e| anyhow::anyhow!("--key {}: {e}", args.key))?;
    let file = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&args.output)
        .with_context(|| {
            format!(
                "creating {} (an existing file is never overwritten)",
                args.output.display()
            )
        })?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(record(args, key, file))
}

async fn record(
    args: &RecordArgs,
    key: zenoh::key_expr::KeyExpr<'static>,
    file: std::fs::File,
) -> Result<RecordReport> {
    let config = crate::service::zenoh::peer_of(zenoh::Config::default(), &args.zenoh)?;
    let session = zenoh::open(config)
        .await
        .map_err(|e| anyhow::anyhow!("opening Zenoh towards {}: {e}", args.zenoh))?;
    let subscriber = session
        .declare_subscriber(key.clone())
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {key}: {e}"))?;
    let start_ns = unix_now_ns();
    let mut mcap = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .library(format!("tracker {}", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::new(file))?;
    mcap.write_metadata(&mcap::records::Metadata {
        name: RECORDER_METADATA.to_string(),
        metadata: [
            ("endpoint", args.zenoh.clone()),
            ("key", args.key.clone()),
            ("start_unix_ns", start_ns.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect(),
    })?;
    mcap.flush()?;
    eprintln!(
        "recording {key} from {} to {}",
        args.zenoh,
        args.output.display()
    );
    let deadline = args
        .duration_s
        .map(|d| tokio::time::Instant::now() + Duration::from_secs_f64(d));
    let mut schemas: HashMap<&'static str, u16> = HashMap::new();
    let mut channels: HashMap<(String, Kind), (u16, u32)> = HashMap::new();
    let (mut samples, mut raw) = (0u64, 0u64);
    let mut last_flush = Instant::now();
    let mut dirty = false;
    let signal = crate::service::wait_for_signal();
    tokio::pin!(signal);
    loop {
        let until = async {
            match deadline {
                Some(d) => tokio::time::sleep_until(d).await,
                None => std::future::pending().await,
            }
        };
        let tick = tokio::time::sleep(CHUNK_INTERVAL.saturating_sub(last_flush.elapsed()));
        tokio::select! {
            _ = &mut signal => break,
            _ = until => break,
            _ = tick => {}
            sample = subscriber.recv_async() => {
                let Ok(sample) = sample else { break };
                let topic = sample.key_expr().as_str().to_string();
                let encoding_text = sample.encoding().to_string();
                let bytes = sample.payload().to_bytes();
                let kind = kind_of(&topic, &encoding_text, &bytes);
                if matches!(kind, Kind::Raw(_)) {
                    raw += 1;
                }
                let entry = match channels.get_mut(&(topic.clone(), kind.clone())) {
                    Some(e) => e,
                    None => {
                        let mut metadata = BTreeMap::new();
                        metadata.insert("zenoh_encoding".to_string(), encoding_text.clone());
                        let (schema_id, message_encoding) = match &kind {
                            Kind::Protobuf(name) => {
                                let id = match schemas.get(name) {
                                    Some(id) => *id,
                                    None => {
                                        let id = mcap.add_schema(name, PROTOBUF, pb::FILE_DESCRIPTOR_SET)?;
                                        schemas.insert(name, id);
                                        id
                                    }
                                };
                                (id, PROTOBUF.to_string())
                            }
                            Kind::Json => (0, "json".to_string()),
                            Kind::Raw(e) => (0, e.clone()),
                        };
                        let id = mcap.add_channel(schema_id, &topic, &message_encoding, &metadata)?;
                        channels.entry((topic.clone(), kind)).or_insert((id, 0))
                    }
                };
                let now = unix_now_ns();
                entry.1 = entry.1.wrapping_add(1);
                mcap.write_to_known_channel(
                    &mcap::records::MessageHeader {
                        channel_id: entry.0,
                        sequence: entry.1,
                        log_time: now,
                        publish_time: now,
                    },
                    &bytes,
                )?;
                samples += 1;
                dirty = true;
            }
        }
        if last_flush.elapsed() >= CHUNK_INTERVAL {
            if dirty {
                mcap.flush()?;
                dirty = false;
            }
            last_flush = Instant::now();
        }
    }
    mcap.write_metadata(&mcap::records::Metadata {
        name: "tracker.recorder_end".to_string(),
        metadata: [
            ("samples".to_string(), samples.to_string()),
            ("raw_samples".to_string(), raw.to_string()),
        ]
        .into(),
    })?;
    mcap.finish()?;
    drop(mcap);
    let _ = subscriber.undeclare().await;
    let _ = session.close().await;
    let bytes = std::fs::metadata(&args.output).map_or(0, |m| m.len());
    Ok(RecordReport {
        output: args.output.display().to_string(),
        samples,
        raw_samples: raw,
        channels: channels.len(),
        bytes,
    })
}
