//! The ground-station page: `GET /` and its three files, compiled into the binary (plain HTML,
//! CSS and JavaScript modules; no build step, nothing fetched from elsewhere). The page reads
//! only the public API: `GET /v1/sessions`, a session's SSE `events`, `image` and
//! `uncertainty.png`.

use axum::extract::Path;
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

use super::http::{ApiError, AppState};
use crate::wire::error::ErrorCode;

/// The page's files: (name under `/ui/`, media type, content).
const FILES: [(&str, &str, &str); 3] = [
    (
        "app.js",
        "text/javascript; charset=utf-8",
        include_str!("web/app.js"),
    ),
    (
        "style.css",
        "text/css; charset=utf-8",
        include_str!("web/style.css"),
    ),
    (
        "index.html",
        "text/html; charset=utf-8",
        include_str!("web/index.html"),
    ),
];

/// `/` (the page; `/?session=ID` selects a session) and `/ui/{file}`.
pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/", get(|| async { file("index.html") }))
        .route(
            "/ui/{name}",
            get(|Path(name): Path<String>| async move { file(&name) }),
        )
}

fn file(name: &str) -> Result<Response, ApiError> {
    let Some(&(_, media, body)) = FILES.iter().find(|(n, _, _)| *n == name) else {
        return Err(ApiError::new(ErrorCode::NotFound, "no such file"));
    };
    Ok((
        [
            (header::CONTENT_TYPE, HeaderValue::from_static(media)),
            // Served from the binary: a new version must not meet an old cached script.
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
            (
                header::HeaderName::from_static("x-content-type-options"),
                HeaderValue::from_static("nosniff"),
            ),
            (
                header::CONTENT_SECURITY_POLICY,
                HeaderValue::from_static(
                    "default-src 'self'; img-src 'self' blob:; style-src 'self'; script-src 'self'",
                ),
            ),
        ],
        body,
    )
        .into_response())
}
