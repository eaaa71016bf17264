//! The Zenoh side: frames in, track updates and uncertainty maps out, a liveliness token and a
//! queryable for a session's latest update.
//!
//! Key expressions (`<platform>` from the config):
//! - `tracker/@v1/<platform>/sessions/<session>/in/frames`: frames in, `application/protobuf`
//!   (`tracker.v1.Frame`; an unset encoding is read as protobuf too), `application/json`, or a
//!   bare `image/png` / `image/jpeg` (numbered by the service in arrival order); the sample's
//!   encoding and bytes go to [`crate::wire::decode`] as they came.
//! - `tracker/@v1/<platform>/sessions/<session>/out/tracks`: every processed frame's
//!   `tracker.v1.TrackUpdate` (protobuf), whatever transport the frame came in by. A query on
//!   this key answers with the session's latest update.
//! - `tracker/@v1/<platform>/sessions/<session>/out/uncertainty`: occupancy sessions'
//!   `tracker.v1.UncertaintyMap` (protobuf, raw 8-bit pixels).
//! - `tracker/@v1/<platform>/sessions/<session>/info`: a query answers with the session as
//!   `GET /v1/sessions/{id}` shows it (JSON), `last_sequence` included: after a restart with
//!   a state dir, the last frame the restored state holds, so a client resends from there.
//! - `tracker/@v1/<platform>/replicas/<replica>`: liveliness token of this service.
//!
//! A sample that cannot be taken is dropped, logged and counted with its reason; nothing is
//! answered on Zenoh (there is nobody to answer).

use std::sync::{Arc, OnceLock};
use std::time::Instant;

use prost::Message;
use thiserror::Error;
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::query::Queryable;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

use super::config::{ServiceSettings, ZenohMode};
use super::metrics::{Metrics, Transport};
use super::registry::{Published, Registry, ServiceError, SessionSink, SessionStart, Sink};
use crate::wire::convert::FrameError;
use crate::wire::decode::FrameEncoding;
use crate::wire::{encoding, pb};

#[derive(Debug, Error)]
pub enum ZenohError {
    #[error("zenoh config: {0}")]
    Config(String),
    #[error("cannot open the Zenoh session: {0}")]
    Open(String),
    #[error("cannot declare {what} on Zenoh: {message}")]
    Declare { what: String, message: String },
}

/// The key-expression prefix of a platform.
pub fn prefix(platform: &str) -> String {
    format!("tracker/@v1/{platform}")
}

/// The Zenoh configuration the settings describe.
pub fn zenoh_config(settings: &ServiceSettings) -> Result<zenoh::Config, ZenohError> {
    let z = &settings.zenoh;
    let config_error = |e: zenoh::Error| ZenohError::Config(e.to_string());
    let mut config = match &z.config_file {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| ZenohError::Config(format!("{}: {e}", path.display())))?,
        None => zenoh::Config::default(),
    };
    let mode = match z.mode {
        ZenohMode::Peer => "\"peer\"",
        ZenohMode::Client => "\"client\"",
    };
    config.insert_json5("mode", mode).map_err(config_error)?;
    let list = |v: &[String]| serde_json::to_string(v).expect("strings serialise");
    config
        .insert_json5("listen/endpoints", &list(&z.listen))
        .map_err(config_error)?;
    config
        .insert_json5("connect/endpoints", &list(&z.connect))
        .map_err(config_error)?;
    config
        .insert_json5(
            "scouting/multicast/enabled",
            if z.multicast_scouting {
                "true"
            } else {
                "false"
            },
        )
        .map_err(config_error)?;
    Ok(config)
}

/// `base` (a config file's, or the default) as a loopback-style peer of one endpoint: mode
/// peer, no listener, `endpoint` to connect to, multicast scouting off. What clients of the
/// service use (`tracker load`, the tests).
pub fn peer_of(mut base: zenoh::Config, endpoint: &str) -> Result<zenoh::Config, ZenohError> {
    let config_error = |e: zenoh::Error| ZenohError::Config(e.to_string());
    base.insert_json5("mode", "\"peer\"")
        .map_err(config_error)?;
    base.insert_json5("listen/endpoints", "[]")
        .map_err(config_error)?;
    base.insert_json5(
        "connect/endpoints",
        &serde_json::to_string(&[endpoint]).expect("strings serialise"),
    )
    .map_err(config_error)?;
    base.insert_json5("scouting/multicast/enabled", "false")
        .map_err(config_error)?;
    Ok(base)
}

pub async fn open(settings: &ServiceSettings) -> Result<Session, ZenohError> {
    zenoh::open(zenoh_config(settings)?)
        .await
        .map_err(|e| ZenohError::Open(e.to_string()))
}

/// Publishes sessions' outputs on Zenoh.
pub struct ZenohSink {
    session: Session,
    prefix: String,
}

impl ZenohSink {
    pub fn new(session: Session, platform: &str) -> Self {
        ZenohSink {
            session,
            prefix: prefix(platform),
        }
    }
}

struct ZenohSessionSink {
    session: Session,
    tracks_key: String,
    uncertainty_key: String,
    // Declared on first use, on the worker thread (declaring blocks; the HTTP handler that
    // creates a session must not).
    tracks: OnceLock<Option<Publisher<'static>>>,
    uncertainty: OnceLock<Option<Publisher<'static>>>,
}

impl Sink for ZenohSink {
    fn open(&self, start: &SessionStart<'_>) -> Box<dyn SessionSink> {
        let base = format!("{}/sessions/{}/out", self.prefix, start.id);
        Box::new(ZenohSessionSink {
            session: self.session.clone(),
            tracks_key: format!("{base}/tracks"),
            uncertainty_key: format!("{base}/uncertainty"),
            tracks: OnceLock::new(),
            uncertainty: OnceLock::new(),
        })
    }
}

impl ZenohSessionSink {
    fn publisher<'a>(
        &self,
        slot: &'a OnceLock<Option<Publisher<'static>>>,
        key: &str,
        schema: &str,
    ) -> Option<&'a Publisher<'static>> {
        slot.get_or_init(|| {
            match self
                .session
                .declare_publisher(key.to_string())
                .encoding(Encoding::APPLICATION_PROTOBUF.with_schema(schema))
                .wait()
            {
                Ok(p) => Some(p),
                Err(e) => {
                    tracing::error!("cannot declare a Zenoh publisher on {key}: {e}");
                    None
                }
            }
        })
        .as_ref()
    }
}

impl SessionSink for ZenohSessionSink {
    fn publish(&self, published: &Published, metrics: &Metrics) {
        let put = |publisher: Option<&Publisher<'static>>, bytes: Vec<u8>, channel| match publisher
            .map(|p| p.put(bytes).wait())
        {
            Some(Ok(())) => metrics.published(channel),
            Some(Err(e)) => {
                tracing::warn!("Zenoh put failed: {e}");
                metrics.publish_error();
            }
            None => metrics.publish_error(),
        };
        let tracks = self.publisher(
            &self.tracks,
            &self.tracks_key,
            encoding::TRACK_UPDATE_SCHEMA,
        );
        put(
            tracks,
            pb::TrackUpdate::from(published.update.as_ref()).encode_to_vec(),
            "zenoh_tracks",
        );
        if let Some(map) = &published.uncertainty {
            let out = self.publisher(
                &self.uncertainty,
                &self.uncertainty_key,
                encoding::UNCERTAINTY_SCHEMA,
            );
            put(out, map.to_pb(false).encode_to_vec(), "zenoh_uncertainty");
        }
    }
}

/// The session id a frames key names (`.../sessions/<id>/in/frames`).
fn session_of(key: &str) -> Option<&str> {
    let rest = key.strip_suffix("/in/frames")?;
    let (_, id) = rest.rsplit_once("/sessions/")?;
    (!id.contains('/')).then_some(id)
}

/// The declarations that make the service reachable on Zenoh.
pub struct ZenohBridge {
    session: Session,
    intake: Option<Subscriber<()>>,
    queryable: Option<Queryable<()>>,
    info: Option<Queryable<()>>,
    token: Option<zenoh::liveliness::LivelinessToken>,
}

impl ZenohBridge {
    /// Declares the frames subscriber, the latest-update queryable and the liveliness token.
    pub async fn start(session: Session, registry: Arc<Registry>) -> Result<Self, ZenohError> {
        let settings = registry.settings();
        let prefix = prefix(&settings.platform);
        let declare_error = |what: &str| {
            let what = what.to_string();
            move |e: zenoh::Error| ZenohError::Declare {
                what,
                message: e.to_string(),
            }
        };
        let frames_key = format!("{prefix}/sessions/*/in/frames");
        let taking = registry.clone();
        let intake = session
            .declare_subscriber(frames_key.clone())
            .callback(move |sample| take(&taking, &sample))
            .await
            .map_err(declare_error(&frames_key))?;
        // A query on a session key answers for every session it matches.
        let queryable = session_queryable(&session, &registry, "out/tracks", |s| {
            let latest = s.latest()?;
            let bytes = pb::TrackUpdate::from(latest.update.as_ref()).encode_to_vec();
            Some((
                bytes,
                Encoding::APPLICATION_PROTOBUF.with_schema(encoding::TRACK_UPDATE_SCHEMA),
            ))
        })
        .await?;
        let info = session_queryable(&session, &registry, "info", |s| {
            let json = serde_json::to_vec(&s.info()).ok()?;
            Some((json, Encoding::APPLICATION_JSON))
        })
        .await?;
        let token_key = format!("{prefix}/replicas/{}", settings.replica);
        let token = session
            .liveliness()
            .declare_token(token_key.clone())
            .await
            .map_err(declare_error(&token_key))?;
        tracing::info!(
            "Zenoh {:?} {} up: frames on {frames_key}, token {token_key}",
            settings.zenoh.mode,
            session.zid()
        );
        Ok(ZenohBridge {
            session,
            intake: Some(intake),
            queryable: Some(queryable),
            info: Some(info),
            token: Some(token),
        })
    }

    /// Stops taking frames (the first step of a shutdown).
    pub async fn stop_intake(&mut self) {
        if let Some(subscriber) = self.intake.take() {
            if let Err(e) = subscriber.undeclare().await {
                tracing::warn!("undeclaring the frames subscriber: {e}");
            }
        }
    }

    /// Undoes every declaration and closes the session.
    pub async fn close(mut self) {
        self.stop_intake().await;
        for q in [self.queryable.take(), self.info.take()]
            .into_iter()
            .flatten()
        {
            let _ = q.undeclare().await;
        }
        if let Some(t) = self.token.take() {
            let _ = t.undeclare().await;
        }
        if let Err(e) = self.session.close().await {
            tracing::warn!("closing the Zenoh session: {e}");
        }
    }
}

/// One frames sample, on Zenoh's own thread as it arrives: the session is found from the key
/// and the sample queued as it came (decoding and checking happen at its turn, on a worker),
/// so intake keeps up with any rate and a flood is shed by the session queue's policy before
/// anything is spent on it. A sample that cannot be taken is counted and logged.
fn take(registry: &Registry, sample: &Sample) {
    let received_at = Instant::now();
    registry.metrics.received(Transport::Zenoh);
    let key = sample.key_expr().as_str();
    let result = session_of(key)
        .ok_or_else(|| ServiceError::UnknownSession(key.to_string()))
        .and_then(|id| {
            let encoding =
                FrameEncoding::of(Transport::Zenoh, Some(&sample.encoding().to_string()))?;
            if sample.payload().len() > registry.settings().max_frame_bytes {
                return Err(ServiceError::Frame(FrameError::TooLarge {
                    got: sample.payload().len(),
                    limit: registry.settings().max_frame_bytes,
                }));
            }
            let bytes = sample.payload().to_bytes().into_owned();
            registry.submit_sample(id, bytes, encoding, received_at)
        });
    if let Err(e) = result {
        tracing::warn!("Zenoh frame on {key} dropped: {e}");
        registry.metrics.dropped(Transport::Zenoh, e.code());
        if let Some(id) = session_of(key) {
            registry.sample_refused(id);
        }
    }
}

/// Declares a queryable on `<prefix>/sessions/*/<suffix>` that answers a query, for each
/// session whose key it matches, with what `answer` gives (nothing: no reply for that one).
async fn session_queryable(
    session: &Session,
    registry: &Arc<Registry>,
    suffix: &'static str,
    answer: impl Fn(&super::registry::Session) -> Option<(Vec<u8>, Encoding)> + Send + Sync + 'static,
) -> Result<Queryable<()>, ZenohError> {
    let key = format!("{}/sessions/*/{suffix}", prefix_of(registry));
    let registry = registry.clone();
    session
        .declare_queryable(key.clone())
        .callback(move |query| {
            for s in registry.list() {
                let key = format!("{}/sessions/{}/{suffix}", prefix_of(&registry), s.id);
                let Ok(k) = KeyExpr::try_from(key) else {
                    continue;
                };
                if !query.key_expr().intersects(&k) {
                    continue;
                }
                let Some((bytes, encoding)) = answer(&s) else {
                    continue;
                };
                if let Err(e) = query.reply(k, bytes).encoding(encoding).wait() {
                    tracing::warn!("Zenoh reply failed: {e}");
                }
            }
        })
        .await
        .map_err(|e| ZenohError::Declare {
            what: key,
            message: e.to_string(),
        })
}

fn prefix_of(registry: &Registry) -> String {
    prefix(&registry.settings().platform)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_keys_name_their_session() {
        assert_eq!(
            session_of("tracker/@v1/taxi/sessions/cam_front/in/frames"),
            Some("cam_front")
        );
        assert_eq!(session_of("tracker/@v1/taxi/sessions/a/b/in/frames"), None);
        assert_eq!(session_of("tracker/@v1/taxi/sessions/a/out/tracks"), None);
    }
}
