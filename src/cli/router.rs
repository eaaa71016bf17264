//! `tracker router`: a Zenoh router in this binary, for the services and detectors that run as
//! Zenoh clients (deploy/compose.yaml, deploy/test-containers.sh).
//!
//! The same Zenoh library as the service, so no second build (`zenohd` from crates.io is a
//! separate, long build of another Zenoh version) and no second image. The configuration is
//! made as `tracker serve` makes its own ([`crate::service::zenoh::zenoh_config`]: the JSON5
//! file first, the listen and connect endpoints and multicast scouting on top), then the mode
//! is set to `router`. No plugin (REST, storages) is loaded: this is routing only.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use crate::service::config::{self, Overrides, ZenohMode};

#[derive(Debug, Args)]
pub struct RouterArgs {
    /// Zenoh endpoint to listen on (repeatable) [default: tcp/127.0.0.1:7447]. In a container:
    /// tcp/0.0.0.0:7447.
    #[arg(long)]
    pub listen: Vec<String>,
    /// Another router to connect to (repeatable).
    #[arg(long)]
    pub connect: Vec<String>,
    /// A Zenoh JSON5 config (TLS certificates, timeouts, ...), read first; mode router, the
    /// endpoints above and multicast scouting off go on top.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// The router's Zenoh configuration.
pub fn zenoh_config(args: &RouterArgs) -> Result<zenoh::Config> {
    // The service's settings, reduced to their Zenoh part: the same endpoint checks and the
    // same layering of file and keys as `tracker serve`.
    let mut settings = config::load(
        None,
        Overrides {
            zenoh_mode: Some(ZenohMode::Peer),
            zenoh_listen: args.listen.clone(),
            zenoh_connect: args.connect.clone(),
            ..Overrides::default()
        },
    )?;
    settings.zenoh.config_file = args.config.clone();
    let mut config = crate::service::zenoh::zenoh_config(&settings)?;
    config
        .insert_json5("mode", "\"router\"")
        .map_err(|e| anyhow::anyhow!("zenoh config: {e}"))?;
    Ok(config)
}

pub fn run(args: &RouterArgs) -> Result<()> {
    let config = zenoh_config(args)?;
    let listen = config
        .get_json("listen/endpoints")
        .unwrap_or_else(|_| "[]".into());
    let _log_guard = super::serve::init_logging(super::serve::LogFormat::Text);
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?
        .block_on(async {
            let session = zenoh::open(config)
                .await
                .map_err(|e| anyhow::anyhow!("cannot open the Zenoh router: {e}"))?;
            tracing::info!(zid = %session.zid(), "Zenoh router listening on {listen}");
            crate::service::wait_for_signal().await;
            tracing::info!("shutting down");
            session
                .close()
                .await
                .map_err(|e| anyhow::anyhow!("closing the Zenoh router: {e}"))?;
            tracing::info!("stopped");
            Ok(())
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(listen: &[&str]) -> RouterArgs {
        RouterArgs {
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: Vec::new(),
            config: None,
        }
    }

    #[test]
    fn router_mode_and_endpoints_on_top() {
        let config = zenoh_config(&args(&["tcp/0.0.0.0:7447"])).unwrap();
        let json = |key: &str| config.get_json(key).unwrap();
        assert_eq!(json("mode"), "\"router\"");
        assert_eq!(
            json("listen/endpoints")
                .parse::<serde_json::Value>()
                .unwrap(),
            serde_json::json!(["tcp/0.0.0.0:7447"])
        );
        assert_eq!(json("scouting/multicast/enabled"), "false");
    }

    #[test]
    fn default_listens_on_loopback_and_bad_endpoints_are_refused() {
        let config = zenoh_config(&args(&[])).unwrap();
        assert!(config
            .get_json("listen/endpoints")
            .unwrap()
            .contains("tcp/127.0.0.1:7447"));
        assert!(zenoh_config(&args(&["0.0.0.0:7447"])).is_err());
    }
}
