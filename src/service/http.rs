//! The HTTP API (axum): sessions, frames, tracks, streams, health, metrics and the OpenAPI
//! document generated from these handlers (`/openapi.json`).
//!
//! Every error is `{"error": {"code", "message"}}` with a stable [`ErrorCode`]; the status
//! follows the code (see [`status_of`]). Bodies are decoded by [`crate::wire::decode`]: this
//! shell passes the bytes and their `Content-Type`. Bodies are read with explicit limits, so an oversized body is a 413
//! with that body, not a dropped connection.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::extract::ws::{Message as WsMessage, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, Query, Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use futures_util::stream::{self, Stream};
use prost::Message;
use serde::Deserialize;
use tokio::sync::{broadcast, watch};
use utoipa::OpenApi;

use super::metrics::{self as service_metrics, Transport};
use super::record::{RecordError, Recorder, RecordingInfo};
use super::registry::{Close, Published, Registry, ServiceError};
use crate::formats::mot::{self, MotTrackBox};
use crate::wire::convert::{self, FrameError};
use crate::wire::decode::{self, FrameEncoding, SpecError};
use crate::wire::error::ErrorCode;
use crate::wire::message::{
    BoundingBox2D, CompressedImage, Detection, ErrorBody, ErrorDetail, Frame, FrameAccepted, Mode,
    OccupancyMap, Payload, RawImage, SessionInfo, SessionSpec, Track, TrackUpdate,
};
use crate::wire::{encoding, pb};

/// Bodies of the JSON control routes (sessions) are small.
const CONTROL_BODY_BYTES: usize = 1 << 20;
/// A session snapshot's bytes (`PUT …/snapshot`): its export history makes it the largest body.
const SNAPSHOT_BODY_BYTES: usize = 64 << 20;
/// The media type of a session snapshot (`src/service/snapshot.rs` has its layout).
const SNAPSHOT_TYPE: &str = "application/octet-stream";
/// How long `?wait=true` waits for the tracker.
const WAIT_TIMEOUT: Duration = Duration::from_secs(10);

#[derive(Clone)]
pub struct AppState {
    pub registry: Arc<Registry>,
    /// Turns true when the service shuts down: streams end.
    pub shutdown: watch::Receiver<bool>,
    /// With `--record` (`[record] dir`): starts and stops recordings.
    pub recorder: Option<Arc<Recorder>>,
}

/// An error answer; its status is its code's ([`status_of`]).
#[derive(Debug)]
pub struct ApiError {
    pub code: ErrorCode,
    pub message: String,
}

impl ApiError {
    pub(super) fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ApiError {
            code,
            message: message.into(),
        }
    }
}

/// The HTTP status of an error code (`docs/SERVICE.md`'s error table; a test keeps them equal).
pub fn status_of(code: ErrorCode) -> StatusCode {
    use ErrorCode as C;
    match code {
        C::MalformedFrame
        | C::MalformedBody
        | C::MissingPayload
        | C::InvalidSessionId
        | C::BadQuery
        | C::BadHeader => StatusCode::BAD_REQUEST,
        C::UnknownSession | C::NotFound | C::NotRecording => StatusCode::NOT_FOUND,
        C::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
        C::SequenceConflict | C::SessionExists | C::RecordingActive | C::RecordingUnavailable => {
            StatusCode::CONFLICT
        }
        C::PayloadTooLarge | C::ImageTooLarge => StatusCode::PAYLOAD_TOO_LARGE,
        C::UnsupportedMediaType | C::UnsupportedImage => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        C::InvalidDetection
        | C::InvalidMap
        | C::InvalidImage
        | C::WrongPayload
        | C::SessionMismatch
        | C::NoDetector
        | C::TooManyDetections
        | C::TooManySamples
        | C::TooManyClasses
        | C::TimestampNotIncreasing
        | C::MapSizeChanged
        | C::InvalidConfig
        | C::InvalidSnapshot
        | C::SnapshotVersion => StatusCode::UNPROCESSABLE_ENTITY,
        C::UpgradeRequired => StatusCode::UPGRADE_REQUIRED,
        C::QueueFull | C::QueueOverflow | C::SessionLimit => StatusCode::TOO_MANY_REQUESTS,
        C::Internal | C::RecordingFailed => StatusCode::INTERNAL_SERVER_ERROR,
        C::Draining | C::Timeout | C::SessionClosed => StatusCode::SERVICE_UNAVAILABLE,
    }
}

/// A blocking task that panicked: a bug, answered as 500 `internal`.
fn internal(e: tokio::task::JoinError) -> ApiError {
    ApiError::new(ErrorCode::Internal, e.to_string())
}

impl From<ServiceError> for ApiError {
    fn from(e: ServiceError) -> Self {
        ApiError::new(e.code(), e.to_string())
    }
}

impl From<SpecError> for ApiError {
    fn from(e: SpecError) -> Self {
        ApiError::new(e.code(), e.to_string())
    }
}

impl From<FrameError> for ApiError {
    fn from(e: FrameError) -> Self {
        ServiceError::Frame(e).into()
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code,
                message: self.message,
            },
        };
        (status_of(self.code), Json(body)).into_response()
    }
}

/// The routes, with `state`.
pub fn router(state: AppState) -> Router {
    Router::new()
        .route("/v1/sessions", get(list_sessions).post(create_session))
        .route("/v1/sessions/{id}", get(get_session).delete(delete_session))
        .route("/v1/sessions/{id}/frames", axum::routing::post(post_frame))
        .route("/v1/sessions/{id}/tracks", get(get_tracks))
        .route("/v1/sessions/{id}/events", get(events))
        .route("/v1/sessions/{id}/stream", get(stream_ws))
        .route("/v1/sessions/{id}/uncertainty.png", get(uncertainty_png))
        .route("/v1/sessions/{id}/image", get(latest_image))
        .route("/v1/sessions/{id}/export", get(export))
        .route(
            "/v1/sessions/{id}/snapshot",
            get(get_snapshot).put(put_snapshot),
        )
        .route(
            "/v1/sessions/{id}/recording",
            get(get_recording)
                .post(start_recording)
                .delete(stop_recording),
        )
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .merge(super::web::routes())
        .fallback(|| async { ApiError::new(ErrorCode::NotFound, "no such route") })
        .method_not_allowed_fallback(|| async {
            ApiError::new(
                ErrorCode::MethodNotAllowed,
                "this route does not take that method",
            )
        })
        .with_state(state)
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "uncertainty-tracker",
        description = "Multi-object tracking that uses the detector's own uncertainty: sessions, frames in, tracks and uncertainty maps out. Every error is {\"error\": {\"code\", \"message\"}}."
    ),
    paths(
        list_sessions,
        create_session,
        get_session,
        delete_session,
        post_frame,
        get_tracks,
        events,
        stream_ws,
        uncertainty_png,
        latest_image,
        export,
        get_snapshot,
        put_snapshot,
        get_recording,
        start_recording,
        stop_recording,
        healthz,
        readyz,
        metrics,
        openapi
    ),
    components(schemas(
        SessionSpec,
        SessionInfo,
        Frame,
        Payload,
        Detection,
        BoundingBox2D,
        CompressedImage,
        RawImage,
        OccupancyMap,
        TrackUpdate,
        Track,
        Mode,
        ErrorBody,
        ErrorDetail,
        ErrorCode,
        FrameAccepted,
        ExportFormat,
        RecordingInfo
    ))
)]
pub struct ApiDoc;

/// The OpenAPI document, pretty JSON.
pub fn openapi_json() -> String {
    ApiDoc::openapi()
        .to_pretty_json()
        .expect("the OpenAPI document serialises")
}

async fn read_body(body: Body, limit: usize) -> Result<Bytes, ApiError> {
    axum::body::to_bytes(body, limit).await.map_err(|e| {
        // axum wraps http-body-util's LengthLimitError; its message is the stable part.
        let too_large = format!("{e:?}").contains("LengthLimitError");
        if too_large {
            ApiError::new(
                ErrorCode::PayloadTooLarge,
                format!("the body is larger than the limit of {limit} bytes"),
            )
        } else {
            ApiError::new(ErrorCode::MalformedBody, format!("reading the body: {e}"))
        }
    })
}

/// The request's `Content-Type` as sent (`None`: unset), for [`decode`] to read.
fn content_type(headers: &HeaderMap) -> Option<String> {
    headers
        .get(header::CONTENT_TYPE)
        .map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned())
}

fn session(registry: &Registry, id: &str) -> Result<Arc<super::registry::Session>, ApiError> {
    registry
        .get(id)
        .ok_or_else(|| ServiceError::UnknownSession(id.to_string()).into())
}

/// List the sessions.
#[utoipa::path(get, path = "/v1/sessions", tag = "sessions",
    responses((status = 200, body = [SessionInfo])))]
async fn list_sessions(State(app): State<AppState>) -> Json<Vec<SessionInfo>> {
    Json(app.registry.list().iter().map(|s| s.info()).collect())
}

/// Create a session (JSON, or a protobuf `tracker.v1.SessionConfig`).
#[utoipa::path(post, path = "/v1/sessions", tag = "sessions",
    request_body(content = Option<SessionSpec>, description = "JSON, or a protobuf SessionConfig; empty: every default"),
    responses(
        (status = 201, body = SessionInfo),
        (status = 400, body = ErrorBody, description = "malformed_body, invalid_session_id"),
        (status = 409, body = ErrorBody, description = "session_exists"),
        (status = 422, body = ErrorBody, description = "invalid_config"),
        (status = 429, body = ErrorBody, description = "session_limit"),
        (status = 503, body = ErrorBody, description = "draining"),
    ))]
async fn create_session(
    State(app): State<AppState>,
    request: Request,
) -> Result<Response, ApiError> {
    let (parts, body) = request.into_parts();
    let bytes = read_body(body, CONTROL_BODY_BYTES).await?;
    let spec = decode::decode_session_spec(&bytes, content_type(&parts.headers).as_deref())?;
    let registry = app.registry.clone();
    // Reading a calibration file is I/O: off the async runtime.
    let session = tokio::task::spawn_blocking(move || registry.create(spec))
        .await
        .map_err(internal)??;
    tracing::info!(session = %session.id, mode = session.mode.as_str(), "session created");
    Ok((StatusCode::CREATED, Json(session.info())).into_response())
}

/// One session.
#[utoipa::path(get, path = "/v1/sessions/{id}", tag = "sessions",
    params(SessionId),
    responses((status = 200, body = SessionInfo), (status = 404, body = ErrorBody)))]
async fn get_session(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
) -> Result<Json<SessionInfo>, ApiError> {
    Ok(Json(session(&app.registry, &id)?.info()))
}

/// Close a session (its queued frames are dropped).
#[utoipa::path(delete, path = "/v1/sessions/{id}", tag = "sessions",
    params(SessionId),
    responses((status = 204), (status = 404, body = ErrorBody)))]
async fn delete_session(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
) -> Result<StatusCode, ApiError> {
    app.registry
        .remove(&id, Close::Deleted)
        .ok_or_else(|| ApiError::from(ServiceError::UnknownSession(id.clone())))?;
    tracing::info!(session = %id, "session deleted");
    Ok(StatusCode::NO_CONTENT)
}

impl From<RecordError> for ApiError {
    fn from(e: RecordError) -> Self {
        let code = match &e {
            RecordError::Unavailable => ErrorCode::RecordingUnavailable,
            RecordError::Active(_) => ErrorCode::RecordingActive,
            RecordError::NotRecording(_) => ErrorCode::NotRecording,
            RecordError::Create { .. } | RecordError::Stopped => ErrorCode::RecordingFailed,
        };
        ApiError::new(code, e.to_string())
    }
}

fn recorder(app: &AppState) -> Result<Arc<Recorder>, ApiError> {
    app.recorder
        .clone()
        .ok_or_else(|| RecordError::Unavailable.into())
}

/// The session's open recording (an MCAP file in the service's record folder).
#[utoipa::path(get, path = "/v1/sessions/{id}/recording", tag = "recordings",
    params(SessionId),
    responses((status = 200, body = RecordingInfo),
              (status = 404, body = ErrorBody, description = "`unknown_session`, `not_recording`"),
              (status = 409, body = ErrorBody, description = "`recording_unavailable`")))]
async fn get_recording(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
) -> Result<Json<RecordingInfo>, ApiError> {
    let recorder = recorder(&app)?;
    session(&app.registry, &id)?;
    recorder
        .status(&id)
        .map(Json)
        .ok_or_else(|| RecordError::NotRecording(id).into())
}

/// Start recording the session, from its next frame on, to `<record dir>/<id>.mcap`
/// (`<id>-2.mcap`, … when that exists): input frames, track updates and uncertainty maps with
/// their protobuf schemas; mid-session, the session's snapshot is attached, so that
/// `tracker replay --format mcap` continues from it.
#[utoipa::path(post, path = "/v1/sessions/{id}/recording", tag = "recordings",
    params(SessionId),
    responses((status = 201, body = RecordingInfo),
              (status = 404, body = ErrorBody),
              (status = 409, body = ErrorBody, description = "`recording_active`, `recording_unavailable`"),
              (status = 500, body = ErrorBody, description = "`recording_failed`: the file cannot be created")))]
async fn start_recording(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
) -> Result<(StatusCode, Json<RecordingInfo>), ApiError> {
    let recorder = recorder(&app)?;
    let s = session(&app.registry, &id)?;
    // Waits for the frame being processed, then encodes the session's snapshot.
    let info = tokio::task::spawn_blocking(move || recorder.start_session(&s))
        .await
        .map_err(internal)??;
    tracing::info!(session = %id, path = %info.path, "recording started");
    Ok((StatusCode::CREATED, Json(info)))
}

/// Stop recording the session: the file is finished (summary, index, footer) before the
/// answer, which counts the frames written and left out.
#[utoipa::path(delete, path = "/v1/sessions/{id}/recording", tag = "recordings",
    params(SessionId),
    responses((status = 200, body = RecordingInfo),
              (status = 404, body = ErrorBody, description = "`unknown_session`, `not_recording`"),
              (status = 409, body = ErrorBody, description = "`recording_unavailable`")))]
async fn stop_recording(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
) -> Result<Json<RecordingInfo>, ApiError> {
    let recorder = recorder(&app)?;
    let s = session(&app.registry, &id)?;
    let info = tokio::task::spawn_blocking(move || recorder.stop_session(&s))
        .await
        .map_err(internal)??;
    Ok(Json(info))
}

/// The session a route names: the schema's pattern is what [`valid_name`] accepts (ids that
/// break it name no session: 404, or 400 `invalid_session_id` where a frame would create one).
///
/// [`valid_name`]: super::config::valid_name
#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Path)]
struct SessionId {
    /// session id
    #[param(
        pattern = "^[A-Za-z0-9_.-]*[A-Za-z0-9_-][A-Za-z0-9_.-]*$",
        max_length = 64
    )]
    id: String,
}

#[derive(Debug, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct FrameQuery {
    /// Answer with the frame's track update once processed (200) instead of 202 at once.
    #[serde(default)]
    wait: bool,
    /// Sequence number of a bare image body (absent: the next in arrival order).
    #[serde(default, deserialize_with = "crate::wire::message::opt_whole")]
    #[param(value_type = Option<i64>, minimum = 0)]
    sequence: Option<u64>,
    /// Timestamp (ns) of a bare image body (absent: the arrival time).
    #[serde(default, deserialize_with = "crate::wire::message::opt_whole")]
    #[param(value_type = Option<i64>, minimum = 0)]
    timestamp_ns: Option<u64>,
}

/// Send a frame: JSON (`application/json`, or no `Content-Type`; a Frame), protobuf
/// (`application/protobuf` or `application/x-protobuf`, a `tracker.v1.Frame`), or a bare
/// `image/png` / `image/jpeg` (optionally `?sequence=&timestamp_ns=`). A frame without a sequence number is numbered in
/// arrival order (one after the session's last accepted frame); one without a timestamp gets
/// its arrival time (ns since the Unix epoch, kept increasing).
#[utoipa::path(post, path = "/v1/sessions/{id}/frames", tag = "frames",
    params(SessionId, FrameQuery),
    request_body(content = Frame, description = "JSON, protobuf or a bare image"),
    responses(
        (status = 200, body = TrackUpdate, description = "processed (with wait=true)"),
        (status = 202, body = FrameAccepted, description = "queued"),
        (status = 400, body = ErrorBody, description = "malformed_frame, missing_payload, invalid_session_id, bad_query"),
        (status = 404, body = ErrorBody, description = "unknown_session (when sessions are not created on first frame)"),
        (status = 409, body = ErrorBody, description = "sequence_conflict: late or repeated"),
        (status = 413, body = ErrorBody, description = "payload_too_large, image_too_large"),
        (status = 415, body = ErrorBody, description = "unsupported_media_type, unsupported_image"),
        (status = 422, body = ErrorBody, description = "invalid_detection, invalid_map, invalid_image, wrong_payload, session_mismatch, no_detector, too_many_*, timestamp_not_increasing, map_size_changed"),
        (status = 429, body = ErrorBody, description = "queue_full, queue_overflow"),
        (status = 503, body = ErrorBody, description = "draining"),
    ))]
async fn post_frame(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
    query: Result<Query<FrameQuery>, axum::extract::rejection::QueryRejection>,
    request: Request,
) -> Result<Response, ApiError> {
    let received_at = Instant::now();
    let registry = app.registry.clone();
    registry.metrics.received(Transport::Http);
    let submitted = match take_frame(&registry, &id, query, request, received_at).await {
        Ok(s) => s,
        Err(e) => {
            registry.metrics.dropped(Transport::Http, e.code);
            return Err(e);
        }
    };
    // From here on the frame is in the queue: whatever becomes of it is counted where it
    // happens (processed by the worker, or dropped there, or pushed out by a newer frame).
    let Some(outcome) = submitted.outcome else {
        return Ok((
            StatusCode::ACCEPTED,
            Json(FrameAccepted {
                session: submitted.session.id.clone(),
                sequence: submitted.sequence,
                queued: submitted.queued as u64,
            }),
        )
            .into_response());
    };
    let published = tokio::time::timeout(WAIT_TIMEOUT, outcome)
        .await
        .map_err(|_| {
            ApiError::new(
                ErrorCode::Timeout,
                "the frame was not processed within 10 s (it stays queued)",
            )
        })?
        .map_err(|_| ApiError::from(ServiceError::SessionClosed))??;
    Ok(Json(published.update.as_ref().clone()).into_response())
}

async fn take_frame(
    registry: &Arc<Registry>,
    id: &str,
    query: Result<Query<FrameQuery>, axum::extract::rejection::QueryRejection>,
    request: Request,
    received_at: Instant,
) -> Result<super::registry::Submitted, ApiError> {
    let Query(query) = query.map_err(|e| ApiError::new(ErrorCode::BadQuery, e.body_text()))?;
    if registry.draining() {
        return Err(ServiceError::Draining.into());
    }
    let limit = registry.settings().max_frame_bytes;
    let (parts, body) = request.into_parts();
    if let Some(length) = parts
        .headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok()?.parse::<u64>().ok())
    {
        if length > limit as u64 {
            // Take (and drop) a moderately oversized body before answering, so the client is
            // not cut off mid-send and reads its 413; beyond 4× the limit the connection just
            // closes after the answer.
            if length <= 4 * limit as u64 {
                let _ = axum::body::to_bytes(body, 4 * limit).await;
            }
            return Err(ApiError::new(
                ErrorCode::PayloadTooLarge,
                format!("the body of {length} bytes is larger than the limit of {limit} bytes"),
            ));
        }
    }
    let encoding = FrameEncoding::of(Transport::Http, content_type(&parts.headers).as_deref())?;
    let bytes = read_body(body, limit).await?;
    let mut frame = decode::decode_frame(&bytes, encoding)?;
    if let FrameEncoding::Image(_) = encoding {
        // A bare image's numbers, when the client gives them, come with the query.
        frame.sequence = query.sequence;
        frame.timestamp_ns = query.timestamp_ns;
    }
    let heavy = matches!(
        frame.payload,
        Payload::Image(_) | Payload::RawImage(_) | Payload::Occupancy(_)
    );
    let (submit_registry, session_id) = (registry.clone(), id.to_string());
    let submit = move || {
        submit_registry.submit(&session_id, frame, Transport::Http, received_at, query.wait)
    };
    if heavy {
        Ok(tokio::task::spawn_blocking(submit)
            .await
            .map_err(internal)??)
    } else {
        Ok(submit()?)
    }
}

#[derive(Debug, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct TracksQuery {
    /// `json` (default) or `protobuf`; an `Accept: application/protobuf` header also works.
    format: Option<String>,
}

/// The session's latest track update (sequence 0 and no tracks before the first frame).
#[utoipa::path(get, path = "/v1/sessions/{id}/tracks", tag = "tracks",
    params(SessionId, TracksQuery),
    responses((status = 200, body = TrackUpdate), (status = 404, body = ErrorBody)))]
async fn get_tracks(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
    Query(q): Query<TracksQuery>,
    headers: HeaderMap,
) -> Result<Response, ApiError> {
    let s = session(&app.registry, &id)?;
    let update = s.latest().map_or_else(
        || TrackUpdate {
            session: s.id.clone(),
            sequence: 0,
            timestamp_ns: 0,
            mode: s.mode,
            tracks: Vec::new(),
        },
        |p| p.update.as_ref().clone(),
    );
    let wants_protobuf = q.format.as_deref() == Some("protobuf")
        || headers
            .get(header::ACCEPT)
            .and_then(|v| v.to_str().ok())
            .is_some_and(|a| a.contains(encoding::PROTOBUF));
    if wants_protobuf {
        return Ok((
            [(
                header::CONTENT_TYPE,
                HeaderValue::from_static(encoding::PROTOBUF),
            )],
            pb::TrackUpdate::from(&update).encode_to_vec(),
        )
            .into_response());
    }
    Ok(Json(update).into_response())
}

/// Server-Sent Events of the session's track updates (`event: track_update`, `id` = sequence
/// number, data = the TrackUpdate JSON). With `Last-Event-ID` the kept updates after it come
/// first; without, the latest update (if any).
#[utoipa::path(get, path = "/v1/sessions/{id}/events", tag = "tracks",
    params(SessionId,
           ("Last-Event-ID" = Option<i64>, Header, description = "resume after this sequence number", nullable = false, minimum = 0)),
    responses((status = 200, content_type = "text/event-stream", description = "track updates"),
              (status = 400, body = ErrorBody, description = "bad_header: Last-Event-ID is no sequence number"),
              (status = 404, body = ErrorBody)))]
async fn events(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, ApiError> {
    let s = session(&app.registry, &id)?;
    let last: Option<u64> = match headers.get("last-event-id") {
        None => None,
        Some(v) => Some(
            v.to_str()
                .ok()
                .and_then(|v| v.trim().parse().ok())
                .filter(|&n| n <= crate::wire::message::MAX_WHOLE)
                .ok_or_else(|| {
                    ApiError::new(
                        ErrorCode::BadHeader,
                        "Last-Event-ID must be a sequence number (a whole number from 0 to 2^63 - 1)",
                    )
                })?,
        ),
    };
    // Subscribe before reading the history, then skip what the history already gave.
    let live = s.subscribe();
    let backlog: std::collections::VecDeque<Arc<TrackUpdate>> = match last {
        Some(after) => s.recent_after(after).into(),
        None => s.latest().map(|p| p.update.clone()).into_iter().collect(),
    };
    struct State {
        backlog: std::collections::VecDeque<Arc<TrackUpdate>>,
        live: broadcast::Receiver<Arc<Published>>,
        sent: Option<u64>,
        shutdown: watch::Receiver<bool>,
    }
    let state = State {
        backlog,
        live,
        sent: last,
        shutdown: app.shutdown.clone(),
    };
    let events = stream::unfold(state, |mut st| async move {
        loop {
            let update = match st.backlog.pop_front() {
                Some(u) => u,
                None => {
                    if *st.shutdown.borrow() {
                        return None;
                    }
                    tokio::select! {
                        _ = st.shutdown.changed() => return None,
                        received = st.live.recv() => match received {
                            Ok(p) => p.update.clone(),
                            // A slow reader skips ahead; it can resume with Last-Event-ID.
                            Err(broadcast::error::RecvError::Lagged(_)) => continue,
                            Err(broadcast::error::RecvError::Closed) => return None,
                        },
                    }
                }
            };
            if st.sent.is_some_and(|s| update.sequence <= s) {
                continue;
            }
            st.sent = Some(update.sequence);
            let event = Event::default()
                .event("track_update")
                .id(update.sequence.to_string())
                .json_data(update.as_ref())
                .expect("track updates serialise");
            return Some((Ok(event), st));
        }
    });
    Ok(Sse::new(events).keep_alive(KeepAlive::default()))
}

/// WebSocket of binary `tracker.v1.StreamMessage`s: every track update, and for occupancy
/// sessions every uncertainty map (raw 8-bit pixels).
#[utoipa::path(get, path = "/v1/sessions/{id}/stream", tag = "tracks",
    params(SessionId),
    responses((status = 101, description = "WebSocket of protobuf StreamMessage"),
              (status = 404, body = ErrorBody),
              (status = 426, body = ErrorBody, description = "upgrade_required: not a WebSocket handshake")))]
async fn stream_ws(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
    upgrade: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let s = session(&app.registry, &id)?;
    let upgrade = upgrade.map_err(|e| {
        ApiError::new(
            ErrorCode::UpgradeRequired,
            format!("GET .../stream is a WebSocket: {}", e.body_text()),
        )
    })?;
    let live = s.subscribe();
    let shutdown = app.shutdown.clone();
    Ok(upgrade.on_upgrade(move |socket| ws_loop(socket, live, shutdown)))
}

async fn ws_loop(
    mut socket: WebSocket,
    mut live: broadcast::Receiver<Arc<Published>>,
    mut shutdown: watch::Receiver<bool>,
) {
    use pb::stream_message::Message as M;
    loop {
        tokio::select! {
            _ = shutdown.changed() => {
                let _ = socket.send(WsMessage::Close(None)).await;
                return;
            }
            incoming = socket.recv() => match incoming {
                None | Some(Err(_)) | Some(Ok(WsMessage::Close(_))) => return,
                Some(Ok(_)) => continue,
            },
            received = live.recv() => {
                let p = match received {
                    Ok(p) => p,
                    Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(broadcast::error::RecvError::Closed) => return,
                };
                let mut messages = vec![M::TrackUpdate(pb::TrackUpdate::from(p.update.as_ref()))];
                if let Some(map) = &p.uncertainty {
                    messages.push(M::Uncertainty(map.to_pb(false)));
                }
                for m in messages {
                    let bytes = pb::StreamMessage { message: Some(m) }.encode_to_vec();
                    if socket.send(WsMessage::Binary(bytes.into())).await.is_err() {
                        return;
                    }
                }
            }
        }
    }
}

/// The latest uncertainty map of an occupancy session, 8-bit grayscale PNG.
#[utoipa::path(get, path = "/v1/sessions/{id}/uncertainty.png", tag = "tracks",
    params(SessionId),
    responses((status = 200, content_type = "image/png", description = "0 = certain, 255 = u of 1"),
              (status = 204, description = "no map yet: a particle session, or an occupancy session before its first frame"),
              (status = 404, body = ErrorBody, description = "unknown_session")))]
async fn uncertainty_png(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
) -> Result<Response, ApiError> {
    let s = session(&app.registry, &id)?;
    let Some(map) = s.latest().and_then(|p| p.uncertainty.clone()) else {
        return Ok(StatusCode::NO_CONTENT.into_response());
    };
    let png = tokio::task::spawn_blocking(move || map.png())
        .await
        .map_err(internal)?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(encoding::PNG),
        )],
        png,
    )
        .into_response())
}

/// The latest camera image through the session's trackers: a PNG or JPEG as it was sent, a
/// raw `rgb8` frame as PNG. Its sequence number is in `X-Sequence`.
#[utoipa::path(get, path = "/v1/sessions/{id}/image", tag = "tracks",
    params(SessionId),
    responses((status = 200, description = "the image: image/png, or image/jpeg for a JPEG frame",
               content(("image/png"), ("image/jpeg")),
               headers(("X-Sequence" = u64, description = "the frame's sequence number"))),
              (status = 204, description = "no image yet: the session's frames are boxes or maps"),
              (status = 404, body = ErrorBody, description = "unknown_session")))]
async fn latest_image(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
) -> Result<Response, ApiError> {
    let s = session(&app.registry, &id)?;
    let Some(frame) = s.latest_image() else {
        return Ok(StatusCode::NO_CONTENT.into_response());
    };
    let sequence = frame.sequence.unwrap_or(0);
    let file = tokio::task::spawn_blocking(move || convert::image_file(&frame))
        .await
        .map_err(internal)?;
    let Some((media, bytes)) = file else {
        return Ok(StatusCode::NO_CONTENT.into_response());
    };
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(media)),
            (
                header::HeaderName::from_static("x-sequence"),
                HeaderValue::from(sequence),
            ),
            (header::CACHE_CONTROL, HeaderValue::from_static("no-store")),
        ],
        bytes,
    )
        .into_response())
}

#[derive(Debug, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
struct ExportQuery {
    /// `mot`: MOTChallenge text, frame = sequence number.
    format: ExportFormat,
}

#[derive(Clone, Copy, Debug, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
enum ExportFormat {
    Mot,
}

/// The session's kept track updates as MOTChallenge text (`frame,id,x,y,w,h,existence,-1,-1,-1`
/// with frame = sequence number), what `tracker replay` writes for the same frames.
#[utoipa::path(get, path = "/v1/sessions/{id}/export", tag = "tracks",
    params(SessionId, ExportQuery),
    responses((status = 200, content_type = "text/plain", description = "MOT text"),
              (status = 404, body = ErrorBody), (status = 400, body = ErrorBody)))]
async fn export(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
    query: Result<Query<ExportQuery>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(ExportQuery {
        format: ExportFormat::Mot,
    }) = query.map_err(|e| ApiError::new(ErrorCode::BadQuery, e.body_text()))?;
    let s = session(&app.registry, &id)?;
    let history = s.rows();
    let text = tokio::task::spawn_blocking(move || {
        let mut boxes = Vec::new();
        for (sequence, rows) in &history {
            for r in rows.iter() {
                boxes.push(MotTrackBox {
                    // MOT frames are u32; sequence numbers beyond that are cut (documented).
                    frame: u32::try_from(*sequence).unwrap_or(u32::MAX),
                    id: r.id,
                    bbox: r.bbox,
                    score: r.existence,
                });
            }
        }
        let mut out = Vec::new();
        mot::write_results(&mut out, &boxes).expect("writing to memory cannot fail");
        out
    })
    .await
    .map_err(internal)?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("text/plain; charset=utf-8"),
        )],
        text,
    )
        .into_response())
}

/// The session's whole state as one file (`application/octet-stream`): tracker state
/// and generators, config, seed, export history, SSE resumption buffer, counters, and
/// `last_sequence`, the last frame it includes. `PUT` of these bytes to another service (same
/// settings) makes a session there that continues exactly as this one would.
#[utoipa::path(get, path = "/v1/sessions/{id}/snapshot", tag = "sessions",
    params(SessionId),
    responses((status = 200, content_type = "application/octet-stream", description = "the snapshot"),
              (status = 404, body = ErrorBody)))]
async fn get_snapshot(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
) -> Result<Response, ApiError> {
    let s = session(&app.registry, &id)?;
    let bytes = tokio::task::spawn_blocking(move || super::snapshot::encode(s.snapshot()))
        .await
        .map_err(internal)?
        .map_err(ServiceError::from)?;
    Ok((
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(SNAPSHOT_TYPE),
        )],
        bytes,
    )
        .into_response())
}

/// Make a session from a snapshot (`GET …/snapshot` of this or another service): it continues
/// exactly where the snapshot's session was; resend the frames after its `last_sequence`. The
/// id in the path must be the snapshot's.
#[utoipa::path(put, path = "/v1/sessions/{id}/snapshot", tag = "sessions",
    params(SessionId),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "a snapshot's bytes"),
    responses((status = 201, body = SessionInfo),
              (status = 400, body = ErrorBody, description = "invalid_session_id, malformed_body"),
              (status = 409, body = ErrorBody, description = "session_exists"),
              (status = 413, body = ErrorBody, description = "payload_too_large"),
              (status = 422, body = ErrorBody, description = "invalid_snapshot (damaged, truncated, another session's, or not fitting this service's settings), snapshot_version"),
              (status = 429, body = ErrorBody, description = "session_limit"),
              (status = 503, body = ErrorBody, description = "draining")))]
async fn put_snapshot(
    State(app): State<AppState>,
    Path(SessionId { id }): Path<SessionId>,
    body: Body,
) -> Result<Response, ApiError> {
    let bytes = read_body(body, SNAPSHOT_BODY_BYTES).await?;
    if !super::config::valid_name(&id) {
        return Err(ServiceError::InvalidSessionId(id).into());
    }
    let registry = app.registry.clone();
    let session = tokio::task::spawn_blocking(move || registry.restore(&id, &bytes))
        .await
        .map_err(internal)??;
    tracing::info!(session = %session.id, last_sequence = ?session.info().last_sequence, "session restored from an uploaded snapshot");
    Ok((StatusCode::CREATED, Json(session.info())).into_response())
}

/// Alive.
#[utoipa::path(get, path = "/healthz", tag = "health", responses((status = 200, description = "ok")))]
async fn healthz() -> &'static str {
    "ok\n"
}

/// Ready: Zenoh is up and the service is not draining.
#[utoipa::path(get, path = "/readyz", tag = "health",
    responses((status = 200, description = "ready"), (status = 503, body = ErrorBody, description = "draining")))]
async fn readyz(State(app): State<AppState>) -> Result<&'static str, ApiError> {
    if app.registry.draining() {
        return Err(ServiceError::Draining.into());
    }
    Ok("ready\n")
}

/// The metrics, OpenMetrics text (what Prometheus scrapes).
#[utoipa::path(get, path = "/metrics", tag = "health",
    responses((status = 200, content_type = "application/openmetrics-text", description = "OpenMetrics text exposition")))]
async fn metrics(State(app): State<AppState>) -> Response {
    let text = app.registry.metrics.render(app.registry.gauges());
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(service_metrics::CONTENT_TYPE),
        )],
        text,
    )
        .into_response()
}

/// This document.
#[utoipa::path(get, path = "/openapi.json", tag = "health",
    responses((status = 200, content_type = "application/json", description = "OpenAPI 3.1")))]
async fn openapi() -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static(encoding::JSON),
        )],
        openapi_json(),
    )
        .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The API's contract: `docs/openapi.json` is what the code generates. After a deliberate
    /// change, `UPDATE_SNAPSHOTS=1 cargo test --lib openapi` rewrites it.
    #[test]
    fn openapi_document_matches_its_snapshot() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/openapi.json");
        let generated = openapi_json() + "\n";
        if std::env::var_os("UPDATE_SNAPSHOTS").is_some() {
            std::fs::write(&path, &generated).unwrap();
        }
        let committed = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(
            committed == generated,
            "docs/openapi.json is stale: rerun with UPDATE_SNAPSHOTS=1 and review the diff"
        );
    }

    /// `docs/SERVICE.md`'s error table, `status → codes`: the backticked names of each row,
    /// remarks in parentheses left out.
    fn documented_statuses() -> Vec<(u16, Vec<String>)> {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/SERVICE.md");
        let text = std::fs::read_to_string(path).unwrap();
        let table = text
            .split_once("| status | codes |")
            .expect("docs/SERVICE.md has the error table")
            .1;
        let mut rows = Vec::new();
        for line in table.lines().skip(2) {
            let Some(row) = line.strip_prefix("| ") else {
                break;
            };
            let (status, codes) = row.split_once(" | ").unwrap();
            let mut bare = String::new();
            let mut depth = 0;
            for c in codes.chars() {
                match c {
                    '(' => depth += 1,
                    ')' => depth -= 1,
                    _ if depth == 0 => bare.push(c),
                    _ => {}
                }
            }
            let names = bare
                .split('`')
                .skip(1)
                .step_by(2)
                .map(str::to_string)
                .collect();
            rows.push((status.trim().parse().unwrap(), names));
        }
        rows
    }

    #[test]
    fn every_error_code_has_its_documented_status() {
        let rows = documented_statuses();
        for (_, names) in &rows {
            for name in names {
                assert!(
                    serde_json::from_value::<ErrorCode>(name.as_str().into()).is_ok(),
                    "docs/SERVICE.md lists `{name}`, which is no error code"
                );
            }
        }
        for &code in ErrorCode::ALL {
            let status = status_of(code);
            assert!(
                status.is_client_error() || status.is_server_error(),
                "{code}: {status}"
            );
            let documented: Vec<u16> = rows
                .iter()
                .filter(|(_, names)| names.iter().any(|n| code == n.as_str()))
                .map(|(status, _)| *status)
                .collect();
            assert_eq!(
                documented,
                [status.as_u16()],
                "{code}: status {status}, docs/SERVICE.md's error table says {documented:?}"
            );
        }
    }

    #[test]
    fn error_bodies_carry_the_code_and_its_status() {
        let response = ApiError::new(ErrorCode::SequenceConflict, "late").into_response();
        assert_eq!(response.status(), StatusCode::CONFLICT);
        let body = ErrorBody {
            error: ErrorDetail {
                code: ErrorCode::SequenceConflict,
                message: "late".into(),
            },
        };
        assert_eq!(
            serde_json::to_value(&body).unwrap(),
            serde_json::json!({"error": {"code": "sequence_conflict", "message": "late"}})
        );
    }
}
