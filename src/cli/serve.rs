//! `tracker serve` and `tracker healthcheck`.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;

use crate::service::config::{self, Overrides, ZenohMode};

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Service configuration (TOML, or JSON5 for a `.json5` name); see configs/service.toml.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// HTTP address [default: 127.0.0.1:8080].
    #[arg(long)]
    pub http: Option<SocketAddr>,
    /// Zenoh endpoint to listen on (repeatable) [default in peer mode: tcp/127.0.0.1:7447].
    #[arg(long = "zenoh-listen")]
    pub zenoh_listen: Vec<String>,
    /// Zenoh endpoint to connect to (repeatable): a router in client mode, or other peers.
    #[arg(long = "zenoh-connect")]
    pub zenoh_connect: Vec<String>,
    #[arg(long = "zenoh-mode", value_enum)]
    pub zenoh_mode: Option<ZenohMode>,
    /// Name of this vehicle or station in every key expression [default: default].
    #[arg(long)]
    pub platform: Option<String>,
    /// Keep every session's state in this folder and restore it at start (config `[state] dir`;
    /// snapshots every `state.snapshot_every_frames` frames, on shutdown, removed on DELETE).
    #[arg(long = "state-dir")]
    pub state_dir: Option<PathBuf>,
    /// Serve a Foxglove WebSocket server (`foxglove.sdk.v1`) on this address, e.g.
    /// 127.0.0.1:8765: every session's boxes, image and uncertainty map, live (config
    /// `[foxglove] listen`) [default: off].
    #[arg(long)]
    pub foxglove: Option<SocketAddr>,
    /// Record every session as an MCAP file `DIR/<session id>.mcap` (config `[record] dir`):
    /// input frames, track updates and uncertainty maps, for Foxglove or `tracker replay
    /// --format mcap`.
    #[arg(long = "record")]
    pub record: Option<PathBuf>,
    /// Log lines on stderr: `text` for people, `json` (one object a line) for log collectors.
    /// The level comes from `RUST_LOG` [default: info].
    #[arg(long = "log-format", value_enum, default_value = "text")]
    pub log_format: LogFormat,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    Text,
    Json,
}

/// Installs the service's log subscriber: lines go through a bounded in-memory queue to a
/// thread of their own that writes stderr, so no worker ever waits on stderr (a stalled
/// reader costs log lines, counted by the writer, never the service). The guard flushes the
/// queue when dropped, at the end of `serve`.
pub(crate) fn init_logging(format: LogFormat) -> tracing_appender::non_blocking::WorkerGuard {
    let (writer, guard) = tracing_appender::non_blocking::NonBlockingBuilder::default()
        .lossy(true)
        .thread_name("tracker-log")
        .finish(std::io::stderr());
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(writer);
    // A second `serve` in one process (tests) keeps the first subscriber.
    let _ = match format {
        LogFormat::Text => builder
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .try_init(),
        LogFormat::Json => builder.json().with_current_span(false).try_init(),
    };
    guard
}

pub fn run(args: &ServeArgs) -> Result<()> {
    let settings = config::load(
        args.config.as_deref(),
        Overrides {
            http: args.http,
            zenoh_listen: args.zenoh_listen.clone(),
            zenoh_connect: args.zenoh_connect.clone(),
            zenoh_mode: args.zenoh_mode,
            platform: args.platform.clone(),
            state_dir: args.state_dir.clone(),
            foxglove: args.foxglove,
            record_dir: args.record.clone(),
        },
    )?;
    let _log_guard = init_logging(args.log_format);
    // Zenoh needs tokio's multi-thread runtime.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(crate::service::serve(settings))?;
    Ok(())
}

#[derive(Debug, Args)]
pub struct HealthcheckArgs {
    /// URL to probe (plain http).
    #[arg(long, default_value = "http://127.0.0.1:8080/readyz")]
    pub url: String,
    #[arg(long = "timeout-s", default_value_t = 2.0)]
    pub timeout_s: f64,
}

/// A minimal HTTP/1.1 GET: the status line decides.
pub fn healthcheck(args: &HealthcheckArgs, stdout: &mut impl Write) -> Result<()> {
    let Some(rest) = args.url.strip_prefix("http://") else {
        bail!("--url must start with http://, got {}", args.url);
    };
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    if !(args.timeout_s > 0.0 && args.timeout_s.is_finite()) {
        bail!("--timeout-s must be positive");
    }
    let timeout = Duration::from_secs_f64(args.timeout_s);
    let addr = authority
        .to_socket_addrs()
        .with_context(|| format!("resolving {authority}"))?
        .next()
        .with_context(|| format!("{authority} resolves to no address"))?;
    let mut stream = TcpStream::connect_timeout(&addr, timeout)
        .with_context(|| format!("connecting to {addr}"))?;
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {authority}\r\nConnection: close\r\n\r\n"
    )?;
    let mut head = [0u8; 64];
    let n = stream.read(&mut head).context("reading the answer")?;
    let line = String::from_utf8_lossy(&head[..n]);
    let status = line.split_whitespace().nth(1).unwrap_or("");
    if status != "200" {
        bail!(
            "{} answered {}",
            args.url,
            line.lines().next().unwrap_or("nothing")
        );
    }
    writeln!(stdout, "ok")?;
    Ok(())
}
