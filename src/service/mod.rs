//! The running service: per-session tracker state and queues, Zenoh publishers and
//! subscribers, the HTTP API.
//!
//! Boundary: async code lives here and only here; tracking work runs off the async runtime
//! (tokio's blocking pool). Layers, outermost first:
//! - [`http`] and [`zenoh`]: transports. They decode bytes into [`crate::wire`] messages and
//!   hand them to the registry; they publish what the registry produces.
//! - [`registry`]: sessions, their queues, workers and subscribers.
//! - [`session`]: one session's trackers, synchronous and deterministic.
//! - [`config`], [`metrics`]: settings read once; counters rendered on `/metrics`.
//! - [`snapshot`], [`store`]: a session's state as one file, and where those files live
//!   (`--state-dir`), written by a thread of their own.
//!
//! Start ([`start`]): with a state dir, every stored session is restored before the Zenoh
//! subscriber and the HTTP server exist, so no frame can reach a session before its state.
//!
//! Shutdown ([`RunningService::shutdown`]): readiness goes false and intake stops (HTTP frames
//! get 503 `draining`, the Zenoh subscriber is undeclared), queued frames finish, streams end,
//! the HTTP server stops, every session is snapshotted (with a state dir), the Foxglove server
//! (with `--foxglove`) closes its connections, then every Zenoh declaration is undone and the
//! Zenoh session closed.

pub mod config;
pub mod foxglove;
pub mod http;
pub mod metrics;
pub mod record;
pub mod registry;
pub mod session;
pub mod snapshot;
pub mod store;
pub mod web;
pub mod zenoh;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use thiserror::Error;
use tokio::sync::watch;

use config::ServiceSettings;
use metrics::Metrics;
use registry::Registry;

#[derive(Debug, Error)]
pub enum StartError {
    #[error(transparent)]
    Zenoh(#[from] zenoh::ZenohError),
    #[error("cannot open the state dir {}: {source}", dir.display())]
    StateDir {
        dir: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot start the Foxglove WebSocket server on {addr}: {source}")]
    Foxglove {
        addr: SocketAddr,
        #[source]
        source: ::foxglove::FoxgloveError,
    },
    #[error("cannot open the record dir {}: {source}", dir.display())]
    RecordDir {
        dir: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot listen for HTTP on {addr}: {source}")]
    Http {
        addr: SocketAddr,
        #[source]
        source: std::io::Error,
    },
}

/// How long a shutdown waits for queued frames.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(10);

/// A started service.
pub struct RunningService {
    pub http_addr: SocketAddr,
    /// Where the Foxglove WebSocket server listens, when it runs.
    pub foxglove_addr: Option<SocketAddr>,
    foxglove: Option<foxglove::FoxgloveServer>,
    registry: Arc<Registry>,
    bridge: zenoh::ZenohBridge,
    shutdown: watch::Sender<bool>,
    http: tokio::task::JoinHandle<std::io::Result<()>>,
    expiry: tokio::task::JoinHandle<()>,
    /// With `[record]`: finished after the sessions close.
    recorder: Option<Arc<record::Recorder>>,
}

/// Opens Zenoh, declares its keys, and starts the HTTP server.
pub async fn start(settings: ServiceSettings) -> Result<RunningService, StartError> {
    let settings = Arc::new(settings);
    let metrics = Arc::new(Metrics::default());
    let snapshots = match &settings.state {
        Some(state) => {
            let store =
                store::DirStore::open(&state.dir).map_err(|source| StartError::StateDir {
                    dir: state.dir.clone(),
                    source,
                })?;
            Some(store::Snapshots::start(
                Arc::new(store),
                state.snapshot_every_frames,
                metrics.clone(),
            ))
        }
        None => None,
    };
    let session = zenoh::open(&settings).await?;
    let mut sinks: Vec<Arc<dyn registry::Sink>> = vec![Arc::new(zenoh::ZenohSink::new(
        session.clone(),
        &settings.platform,
    ))];
    let foxglove = match settings.foxglove {
        Some(addr) => {
            let server = foxglove::FoxgloveServer::start(addr, &settings.platform)
                .await
                .map_err(|source| StartError::Foxglove { addr, source })?;
            tracing::info!("Foxglove WebSocket on ws://{}", server.local_addr());
            sinks.push(server.sink());
            Some(server)
        }
        None => None,
    };
    let recorder = record::Recorder::start(&settings).map_err(|source| StartError::RecordDir {
        dir: settings
            .record
            .as_ref()
            .map(|r| r.dir.clone())
            .unwrap_or_default(),
        source,
    })?;
    if let Some(r) = recorder.as_ref().filter(|r| r.every_session()) {
        sinks.push(r.clone());
    }
    let registry = Arc::new(Registry::new(settings.clone(), metrics, sinks, snapshots));
    if let Some(state) = &settings.state {
        let restoring = registry.clone();
        let started = std::time::Instant::now();
        let restored = tokio::task::spawn_blocking(move || restoring.restore_all())
            .await
            .unwrap_or_default();
        tracing::info!(
            sessions = restored.sessions,
            rejected = restored.rejected,
            "state dir {}: restored in {:.1} ms",
            state.dir.display(),
            started.elapsed().as_secs_f64() * 1e3
        );
    }
    let bridge = zenoh::ZenohBridge::start(session, registry.clone()).await?;
    let listener = tokio::net::TcpListener::bind(settings.http)
        .await
        .map_err(|source| StartError::Http {
            addr: settings.http,
            source,
        })?;
    let http_addr = listener.local_addr().map_err(|source| StartError::Http {
        addr: settings.http,
        source,
    })?;
    let (shutdown, shutdown_rx) = watch::channel(false);
    let app = http::router(http::AppState {
        registry: registry.clone(),
        shutdown: shutdown_rx.clone(),
        recorder: recorder.clone(),
    });
    let mut stop_http = shutdown_rx.clone();
    let http = tokio::spawn(async move {
        axum::serve(listener, app)
            .with_graceful_shutdown(async move {
                let _ = stop_http.wait_for(|stop| *stop).await;
            })
            .await
    });
    let expiring = registry.clone();
    let expiry = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        loop {
            tick.tick().await;
            let n = expiring.expire_idle();
            if n > 0 {
                tracing::info!("closed {n} idle sessions");
            }
        }
    });
    tracing::info!("HTTP on http://{http_addr}");
    Ok(RunningService {
        http_addr,
        foxglove_addr: foxglove.as_ref().map(foxglove::FoxgloveServer::local_addr),
        foxglove,
        registry,
        bridge,
        shutdown,
        http,
        expiry,
        recorder,
    })
}

impl RunningService {
    pub fn registry(&self) -> &Arc<Registry> {
        &self.registry
    }

    /// The graceful shutdown; returns whether every queued frame was processed in time.
    pub async fn shutdown(mut self) -> bool {
        self.registry.start_draining();
        self.bridge.stop_intake().await;
        let registry = self.registry.clone();
        let drained = tokio::task::spawn_blocking(move || registry.wait_idle(DRAIN_TIMEOUT))
            .await
            .unwrap_or(false);
        let _ = self.shutdown.send(true);
        match tokio::time::timeout(Duration::from_secs(5), &mut self.http).await {
            Ok(Ok(Err(e))) => tracing::warn!("HTTP server: {e}"),
            Err(_) => {
                tracing::warn!("HTTP connections still open after 5 s: closing them");
                self.http.abort();
            }
            _ => {}
        }
        self.expiry.abort();
        let registry = self.registry.clone();
        let _ = tokio::task::spawn_blocking(move || registry.snapshot_all_and_stop()).await;
        for s in self.registry.list() {
            self.registry.remove(&s.id, registry::Close::Shutdown);
        }
        if let Some(server) = self.foxglove.take() {
            server.stop().await;
        }
        if let Some(recorder) = self.recorder.take() {
            let _ = tokio::task::spawn_blocking(move || recorder.stop()).await;
        }
        self.bridge.close().await;
        tracing::info!(drained, "stopped");
        drained
    }
}

/// `tracker serve`: runs until SIGINT or SIGTERM, then shuts down gracefully.
pub async fn serve(settings: ServiceSettings) -> Result<(), StartError> {
    let running = start(settings).await?;
    wait_for_signal().await;
    tracing::info!("shutting down");
    running.shutdown().await;
    Ok(())
}

/// Returns on SIGINT or SIGTERM.
pub async fn wait_for_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("installing a SIGTERM handler");
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    let _ = ctrl_c.await;
}
