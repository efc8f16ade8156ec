//! The REST side of the service (axum, `geogs serve --http ADDR`): sessions, trajectories,
//! rendered views, the map as 3DGS PLY and the MCAP log, for cloud pipelines and remote
//! clients. Every session route needs `Authorization: Bearer T` with the session's token or
//! the server's API key; errors are `application/problem+json`. Knows sessions only through
//! `service::session`, nothing of kernels.

pub mod schema;
pub mod viewer;

use std::io::Write;
use std::sync::Arc;

use axum::body::Body;
use axum::extract::{FromRequestParts, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use bytes::Bytes;
use tokio::sync::{mpsc, Semaphore};
use tokio_stream::wrappers::ReceiverStream;

use utoipa::OpenApi;
use utoipa_axum::{router::OpenApiRouter, routes};

use super::problem::Problem;
use super::session::view::{RenderRequest, ViewPose};
use super::session::{Session, SessionManager};
use crate::geometry::Se3;
use crate::trajectory::TrajectoryFormat;
use schema::{
    FrameList, FrameResultJson, FramesQuery, ListQuery, ProblemBody, Ready, RenderQuery,
    SessionDetail, SessionEventJson, SessionList, SessionSummary, TrajectoryQuery,
};

/// axum's `Query`, its rejection (a malformed number, a duplicate field, …) answered as
/// problem+json instead of axum's plain text.
struct Query<T>(T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned> FromRequestParts<S> for Query<T> {
    type Rejection = Problem;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, Problem> {
        axum::extract::Query::<T>::from_request_parts(parts, state)
            .await
            .map(|q| Query(q.0))
            .map_err(|e| Problem::bad_request(bounded(e.body_text())))
    }
}

/// axum's `Path`, its rejection (a segment that is not UTF-8, say) answered as problem+json.
struct Path<T>(T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned + Send> FromRequestParts<S> for Path<T> {
    type Rejection = Problem;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, Problem> {
        axum::extract::Path::<T>::from_request_parts(parts, state)
            .await
            .map(|p| Path(p.0))
            .map_err(|e| Problem::bad_request(bounded(e.body_text())))
    }
}

/// An extractor's message, which may quote the request, cut to a readable length.
fn bounded(mut text: String) -> String {
    const MAX: usize = 300;
    if text.len() > MAX {
        let mut end = MAX;
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        text.truncate(end);
        text.push('…');
    }
    text
}

/// Shared by the handlers.
#[derive(Clone)]
struct AppState {
    manager: Arc<SessionManager>,
    renders: Arc<Semaphore>,
}

/// The REST API's routes over `manager`, with `/openapi.json` generated from them.
pub fn router(manager: Arc<SessionManager>) -> Router {
    let renders = Arc::new(Semaphore::new(
        manager.config().max_concurrent_renders.max(1),
    ));
    let (routes, api) = api_routes().split_for_parts();
    let api = Arc::new(api);
    routes
        .route(
            "/openapi.json",
            get(move || {
                let api = api.clone();
                async move { Json(api.as_ref().clone()) }
            }),
        )
        .merge(viewer::routes())
        .fallback(|| async { Problem::new(StatusCode::NOT_FOUND, "no such endpoint") })
        .method_not_allowed_fallback(|| async {
            Problem::new(
                StatusCode::METHOD_NOT_ALLOWED,
                "this endpoint does not take that method (see /openapi.json)",
            )
        })
        .with_state(AppState { manager, renders })
}

/// Every documented route: mounted and described by the same `routes!` calls, so the
/// document cannot miss or invent one.
fn api_routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(schema::ApiDoc::openapi())
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
        .routes(routes!(list_sessions))
        .routes(routes!(get_session, delete_session))
        .routes(routes!(trajectory))
        .routes(routes!(frames))
        .routes(routes!(latest_frame))
        .routes(routes!(render))
        .routes(routes!(map_ply))
        .routes(routes!(far_field_png))
        .routes(routes!(log_mcap))
        .routes(routes!(events))
}

/// The OpenAPI document `/openapi.json` serves.
pub fn openapi() -> utoipa::openapi::OpenApi {
    api_routes().split_for_parts().1
}

/// Serves `router(manager)` on `listener`, under the server's connection limits, until
/// `shutdown` resolves.
pub async fn serve_http(
    manager: Arc<SessionManager>,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let (limits, metrics) = (manager.config().connections, manager.metrics().clone());
    let h = super::conn::Protocols::Http1And2;
    super::conn::serve(listener, router(manager), h, limits, metrics, shutdown).await
}

/// The bearer secret of a request, or "" without one (read as gRPC reads it).
fn bearer(headers: &HeaderMap) -> String {
    super::auth::Credentials::from_headers(headers).bearer
}

/// The session a route's `{id}` names, opened by the request's bearer secret (the session's
/// token or the server's API key). Every session route takes it, so none can forget the
/// check, and it runs before the route's other parameters are read.
struct AuthorizedSession(Arc<Session>);

impl FromRequestParts<AppState> for AuthorizedSession {
    type Rejection = Problem;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        st: &AppState,
    ) -> Result<Self, Problem> {
        let Path(id) = Path::<String>::from_request_parts(parts, st).await?;
        Ok(Self(st.manager.authorize(&id, &bearer(&parts.headers))?))
    }
}

/// Admission to the calls that are not about one session (listing): the server has no API
/// key, or the request brings it (`SessionManager::admit`, gRPC's rule too).
struct AdminKey;

impl FromRequestParts<AppState> for AdminKey {
    type Rejection = Problem;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        st: &AppState,
    ) -> Result<Self, Problem> {
        let call = format!("{} {}", parts.method, parts.uri.path());
        st.manager.admit(&call, &bearer(&parts.headers))?;
        Ok(Self)
    }
}

#[utoipa::path(get, path = "/healthz", tag = "server",
    responses((status = 200, description = "The process is up", body = String, content_type = "text/plain")))]
async fn healthz() -> &'static str {
    "ok\n"
}

/// Ready while the server takes new sessions: not draining and below its session limit.
#[utoipa::path(get, path = "/readyz", tag = "server", responses(
    (status = 200, description = "Taking new sessions", body = Ready),
    (status = 503, description = "Draining or at the session limit", body = ProblemBody, content_type = "application/problem+json")))]
async fn readyz(State(st): State<AppState>) -> Response {
    if st.manager.has_capacity() {
        return Json(Ready { ready: true }).into_response();
    }
    let why = if st.manager.is_draining() {
        "the server is draining"
    } else {
        "the server is at its session limit"
    };
    Problem::new(StatusCode::SERVICE_UNAVAILABLE, why)
        .retry_after(5)
        .into_response()
}

/// Prometheus text (exposition format 0.0.4).
#[utoipa::path(get, path = "/metrics", tag = "server",
    responses((status = 200, description = "Prometheus text exposition format 0.0.4", body = String, content_type = "text/plain; version=0.0.4")))]
async fn metrics(State(st): State<AppState>) -> Response {
    let text = st.manager.metrics().render(&st.manager.gauges());
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response()
}

/// Sessions, oldest first, paginated as `ListSessions`. With an API key configured, only
/// with the key; never with secrets or server paths.
#[utoipa::path(get, path = "/v1/sessions", tag = "sessions", params(ListQuery), security(("bearer" = [])), responses(
    (status = 200, description = "One page of sessions", body = SessionList),
    (status = 400, description = "A malformed page token", body = ProblemBody, content_type = "application/problem+json"),
    (status = 401, description = "The server has an API key and the request lacks it", body = ProblemBody, content_type = "application/problem+json")))]
async fn list_sessions(
    _: AdminKey,
    State(st): State<AppState>,
    Query(q): Query<ListQuery>,
) -> Result<Json<SessionList>, Problem> {
    let size = SessionManager::page_size(q.page_size);
    let (page, next) = st.manager.list_page(size, &q.page_token)?;
    Ok(Json(SessionList {
        sessions: page.iter().map(SessionSummary::from).collect(),
        next_page_token: next,
    }))
}

#[utoipa::path(get, path = "/v1/sessions/{id}", tag = "sessions", params(("id" = String, Path, description = "The session id")), security(("bearer" = [])), responses(
    (status = 200, description = "The session", body = SessionDetail), (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json")))]
async fn get_session(
    AuthorizedSession(s): AuthorizedSession,
) -> Result<Json<SessionDetail>, Problem> {
    let s = s.snapshot();
    Ok(Json(SessionDetail::from(&s)))
}

/// Closes the session (its final adjustment runs first), then deletes its folder.
#[utoipa::path(delete, path = "/v1/sessions/{id}", tag = "sessions", params(("id" = String, Path, description = "The session id")), security(("bearer" = [])), responses(
    (status = 204, description = "Closed and removed"), (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json")))]
async fn delete_session(
    AuthorizedSession(s): AuthorizedSession,
    State(st): State<AppState>,
) -> Result<StatusCode, Problem> {
    let id = s.id.clone();
    // A failed session still goes: deleting is what the owner asked for.
    if let Err(e) = s.close().await {
        tracing::info!(session = %id, error = %e, "deleting a session that had failed");
    }
    st.manager.remove(&id);
    let dir = s.dir().to_path_buf();
    tokio::task::spawn_blocking(move || std::fs::remove_dir_all(&dir))
        .await
        .map_err(|e| Problem::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
        .or_else(|e| match e.kind() {
            std::io::ErrorKind::NotFound => Ok(()),
            _ => Err(Problem::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("the session is closed but its folder could not be deleted: {e}"),
            )),
        })?;
    tracing::info!(session = %id, "session deleted");
    Ok(StatusCode::NO_CONTENT)
}

/// Every resolved frame's pose (or the keyframes'), camera-to-world: `tum` (default), `kitti`
/// or `json`.
#[utoipa::path(get, path = "/v1/sessions/{id}/trajectory", tag = "results", params(("id" = String, Path, description = "The session id"), TrajectoryQuery), security(("bearer" = [])), responses(
    (status = 200, description = "Camera-to-world poses: TUM or KITTI text, or JSON", content(
        (String = "text/plain"), (schema::PoseList = "application/json"))),
    (status = 400, description = "A malformed parameter", body = ProblemBody, content_type = "application/problem+json"), (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json")))]
async fn trajectory(
    AuthorizedSession(s): AuthorizedSession,
    Query(q): Query<TrajectoryQuery>,
) -> Result<Response, Problem> {
    let (format, mime) = match q.format.as_deref().unwrap_or("tum") {
        "tum" => (TrajectoryFormat::Tum, "text/plain; charset=utf-8"),
        "kitti" => (TrajectoryFormat::Kitti, "text/plain; charset=utf-8"),
        "json" => (TrajectoryFormat::Json, "application/json"),
        other => {
            return Err(Problem::bad_request(format!(
                "unknown format {}: use tum, kitti or json",
                super::session::echo(other)
            )))
        }
    };
    let t = s.trajectory(q.keyframes).await?;
    Ok(([(header::CONTENT_TYPE, mime)], t.to_string(format)).into_response())
}

/// The results of the session's frames from sequence number `from` on, as the stream sent
/// them: for a client that got a `gap` in its stream (it read too slowly), or that reads them
/// afterwards. The newest 20 000 are kept, in memory (none for sessions from before a
/// restart: their poses are in `trajectory`).
#[utoipa::path(get, path = "/v1/sessions/{id}/frames", tag = "results", params(("id" = String, Path, description = "The session id"), FramesQuery), security(("bearer" = [])), responses(
    (status = 200, description = "One page of frame results, oldest first", body = FrameList),
    (status = 400, description = "A malformed parameter", body = ProblemBody, content_type = "application/problem+json"), (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json")))]
async fn frames(
    AuthorizedSession(s): AuthorizedSession,
    Query(q): Query<FramesQuery>,
) -> Result<Json<FrameList>, Problem> {
    let limit = q.limit.unwrap_or(1000).clamp(1, 10_000);
    let (page, oldest_kept) = s.results(q.from, limit + 1);
    let next_from = page.get(limit).map(|r| r.sequence);
    Ok(Json(FrameList {
        frames: page.iter().take(limit).map(FrameResultJson::from).collect(),
        oldest_kept,
        next_from,
    }))
}

/// The newest frame the session took up, at its working resolution reduced to at most 160 wide,
/// as JPEG: the viewer's "latest frame". Kept in memory only (409 before the first frame and
/// for sessions from before a restart).
#[utoipa::path(get, path = "/v1/sessions/{id}/frames/latest.jpg", tag = "results", params(("id" = String, Path, description = "The session id")), security(("bearer" = [])), responses(
    (status = 200, description = "The latest frame, at most 160 pixels wide", content_type = "image/jpeg"),
    (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "No frame yet (or a session from before a restart)", body = ProblemBody, content_type = "application/problem+json")))]
async fn latest_frame(AuthorizedSession(s): AuthorizedSession) -> Result<Response, Problem> {
    let Some(img) = s.latest_frame() else {
        return Err(Problem::new(
            StatusCode::CONFLICT,
            "the session has no frame in memory (none yet, or it is from before a restart)",
        ));
    };
    let jpeg = encoded(
        move |out| {
            ::image::codecs::jpeg::JpegEncoder::new_with_quality(out, 85).encode_image(img.as_ref())
        },
        "the frame",
    )
    .await?;
    Ok(([(header::CONTENT_TYPE, "image/jpeg")], jpeg).into_response())
}

/// An image encoded by `encode` on a blocking thread; a failure is a 500 naming `what`.
async fn encoded(
    encode: impl FnOnce(&mut std::io::Cursor<Vec<u8>>) -> ::image::ImageResult<()> + Send + 'static,
    what: &'static str,
) -> Result<Vec<u8>, Problem> {
    tokio::task::spawn_blocking(move || {
        let mut out = std::io::Cursor::new(Vec::new());
        encode(&mut out).map(|_| out.into_inner())
    })
    .await
    .map_err(|e| Problem::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
    .map_err(|e| {
        Problem::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("encoding {what}: {e}"),
        )
    })
}

/// Comma-separated finite numbers, exactly `n` of them.
fn numbers(name: &str, text: &str, n: usize) -> Result<Vec<f64>, Problem> {
    let v: Result<Vec<f64>, _> = text.split(',').map(|x| x.trim().parse::<f64>()).collect();
    match v {
        Ok(v) if v.len() == n && v.iter().all(|x| x.is_finite()) => Ok(v),
        _ => Err(Problem::bad_request(format!(
            "{name} must be {n} comma-separated finite numbers, got {}",
            super::session::echo(text)
        ))),
    }
}

/// `tx,ty,tz,qx,qy,qz,qw`, camera-to-world as in TUM files, to world→camera.
fn parse_pose(text: &str) -> Result<Se3, Problem> {
    let v = numbers("pose (tx,ty,tz,qx,qy,qz,qw, camera-to-world)", text, 7)?;
    let q = glam::DQuat::from_xyzw(v[3], v[4], v[5], v[6]);
    let norm = q.length();
    if !(norm > 1e-6) {
        return Err(Problem::bad_request(
            "pose: the quaternion (qx,qy,qz,qw) must not be zero",
        ));
    }
    let t_wc = Se3::new(q / norm, glam::DVec3::new(v[0], v[1], v[2]));
    Ok(t_wc.inverse())
}

#[derive(Clone, Copy, PartialEq)]
enum Encoding {
    Png,
    Jpeg,
}

/// The encoding `Accept` prefers (RFC 9110 §12.5.1): each of PNG and JPEG gets the weight of
/// the most specific range that matches it (`image/png` over `image/*` over `*/*`), `q=0`
/// refuses it, the higher weight wins and PNG wins a tie; no header means PNG. `None` when
/// neither is acceptable (406).
fn encoding(headers: &HeaderMap) -> Option<Encoding> {
    let Some(accept) = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()) else {
        return Some(Encoding::Png);
    };
    let (png, jpeg) = (accept_weight(accept, "png"), accept_weight(accept, "jpeg"));
    match (png, jpeg) {
        (p, j) if p > 0.0 && p >= j => Some(Encoding::Png),
        (_, j) if j > 0.0 => Some(Encoding::Jpeg),
        _ => None,
    }
}

/// The weight `accept` gives `image/SUBTYPE`: the `q` of its most specific matching range, 0
/// when none matches. A malformed `q` counts as 1, as most servers read it.
pub fn accept_weight(accept: &str, subtype: &str) -> f64 {
    let mut best: Option<(u8, f64)> = None;
    for range in accept.split(',') {
        let mut parts = range.split(';');
        let media = parts.next().unwrap_or("").trim().to_ascii_lowercase();
        let specificity = match media.split_once('/') {
            Some(("image", s)) if s == subtype => 3,
            Some(("image", "*")) => 2,
            Some(("*", "*")) => 1,
            _ => continue,
        };
        let q = parts
            .filter_map(|p| p.split_once('='))
            .find(|(k, _)| k.trim().eq_ignore_ascii_case("q"))
            .map_or(1.0, |(_, v)| v.trim().parse::<f64>().unwrap_or(1.0))
            .clamp(0.0, 1.0);
        if best.is_none_or(|(s, _)| specificity > s) {
            best = Some((specificity, q));
        }
    }
    best.map_or(0.0, |(_, q)| q)
}

/// The map rendered from `pose=` (camera-to-world) or `keyframe=N`, with the session's camera
/// (or `intrinsics=fx,fy,cx,cy`) at the session's frame size (or `width=&height=`): colour as
/// PNG or JPEG (`Accept`), or `output=depth` as a 16-bit PNG in millimetres (0: no surface).
#[utoipa::path(get, path = "/v1/sessions/{id}/render", tag = "results", params(("id" = String, Path, description = "The session id"), RenderQuery), security(("bearer" = [])), responses(
    (status = 200, description = "The rendered view", content(("image/png"), ("image/jpeg"))),
    (status = 400, description = "A malformed parameter", body = ProblemBody, content_type = "application/problem+json"), (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"),
    (status = 406, description = "Accept names neither PNG nor JPEG", body = ProblemBody, content_type = "application/problem+json"),
    (status = 409, description = "Nothing to serve yet", body = ProblemBody, content_type = "application/problem+json"),
    (status = 413, description = "Larger than the server's render limit", body = ProblemBody, content_type = "application/problem+json"),
    (status = 429, description = "Too many renders in flight (Retry-After)", body = ProblemBody, content_type = "application/problem+json")))]
async fn render(
    AuthorizedSession(s): AuthorizedSession,
    State(st): State<AppState>,
    Query(q): Query<RenderQuery>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    let pose = match (&q.pose, q.keyframe) {
        (Some(p), None) => ViewPose::Pose(parse_pose(p)?),
        (None, Some(k)) => ViewPose::Keyframe(k),
        _ => {
            return Err(Problem::bad_request(
                "give exactly one of pose=tx,ty,tz,qx,qy,qz,qw and keyframe=N",
            ))
        }
    };
    let intrinsics = match &q.intrinsics {
        Some(t) => {
            let v = numbers("intrinsics (fx,fy,cx,cy)", t, 4)?;
            Some([v[0], v[1], v[2], v[3]])
        }
        None => None,
    };
    let size = match (q.width, q.height) {
        (Some(w), Some(h)) => Some((w, h)),
        (None, None) => None,
        _ => {
            return Err(Problem::bad_request(
                "give both width and height, or neither",
            ))
        }
    };
    let depth = match q.output.as_deref() {
        None | Some("color") => false,
        Some("depth") => true,
        Some(o) => {
            return Err(Problem::bad_request(format!(
                "unknown output {}: use color or depth",
                super::session::echo(o)
            )))
        }
    };
    let enc = if depth {
        Encoding::Png
    } else {
        encoding(&headers).ok_or_else(|| {
            Problem::new(
                StatusCode::NOT_ACCEPTABLE,
                "renders are image/png or image/jpeg",
            )
        })?
    };
    let max = st.manager.config().max_render_pixels;
    if let Some((w, h)) = size.or(s.expected_size()) {
        if w as u64 * h as u64 > max {
            return Err(Problem::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                format!("a {w}x{h} render exceeds the server's {max} pixels"),
            ));
        }
    }
    let Ok(_permit) = st.renders.clone().try_acquire_owned() else {
        return Err(Problem::new(
            StatusCode::TOO_MANY_REQUESTS,
            format!(
                "{} renders are in progress, the server's limit",
                st.manager.config().max_concurrent_renders
            ),
        )
        .retry_after(1));
    };
    let req = RenderRequest {
        pose,
        intrinsics,
        size,
    };
    let t0 = std::time::Instant::now();
    let view = s.render(st.manager.gpu(), req).await?;
    let (bytes, mime) = tokio::task::spawn_blocking(move || encode(view, depth, enc))
        .await
        .map_err(|e| Problem::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()))?
        .map_err(|e| Problem::new(StatusCode::INTERNAL_SERVER_ERROR, e))?;
    st.manager
        .metrics()
        .render_seconds
        .observe(t0.elapsed().as_secs_f64());
    Ok(([(header::CONTENT_TYPE, mime)], bytes).into_response())
}

fn encode(
    view: crate::slam::view::RenderedView,
    depth: bool,
    enc: Encoding,
) -> Result<(Vec<u8>, &'static str), String> {
    let mut out = std::io::Cursor::new(Vec::new());
    let (w, h) = view.rgb.dimensions();
    let r = if depth {
        let mm: Vec<u16> = view
            .depth
            .iter()
            .map(|z| (z * 1000.0).round().clamp(0.0, 65535.0) as u16)
            .collect();
        let img = ::image::ImageBuffer::<::image::Luma<u16>, _>::from_raw(w, h, mm)
            .expect("one depth per pixel");
        img.write_to(&mut out, ::image::ImageFormat::Png)
    } else if enc == Encoding::Jpeg {
        ::image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90).encode_image(&view.rgb)
    } else {
        view.rgb.write_to(&mut out, ::image::ImageFormat::Png)
    };
    r.map_err(|e| format!("encoding the render: {e}"))?;
    let mime = if enc == Encoding::Jpeg {
        "image/jpeg"
    } else {
        "image/png"
    };
    Ok((out.into_inner(), mime))
}

/// Writes into a response body chunk by chunk from a blocking task; fails (ending the task)
/// once the client has gone.
struct ChunkWriter {
    tx: mpsc::Sender<Result<Bytes, std::io::Error>>,
    buf: Vec<u8>,
}

const CHUNK: usize = 64 << 10;

impl ChunkWriter {
    fn send(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let chunk = Bytes::from(std::mem::replace(&mut self.buf, Vec::with_capacity(CHUNK)));
        self.tx
            .blocking_send(Ok(chunk))
            .map_err(|_| std::io::Error::new(std::io::ErrorKind::BrokenPipe, "client gone"))
    }
}

impl Write for ChunkWriter {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(data);
        if self.buf.len() >= CHUNK {
            self.send()?;
        }
        Ok(data.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.send()
    }
}

/// A body produced by `produce` on a blocking thread, streamed as it is written.
fn streamed(
    produce: impl FnOnce(&mut ChunkWriter) -> std::io::Result<()> + Send + 'static,
) -> Body {
    let (tx, rx) = mpsc::channel(4);
    tokio::task::spawn_blocking(move || {
        let mut w = ChunkWriter {
            tx: tx.clone(),
            buf: Vec::with_capacity(CHUNK),
        };
        if let Err(e) = produce(&mut w).and_then(|_| w.flush()) {
            // The client sees a truncated body (the connection is reset), never a short one
            // that looks complete.
            let _ = tx.blocking_send(Err(e));
        }
    });
    Body::from_stream(ReceiverStream::new(rx))
}

/// A file of the session's folder, streamed with its length. A missing file is 409 with
/// `missing`, or "the session has no NAME yet".
async fn file_response(
    path: std::path::PathBuf,
    mime: &'static str,
    missing: Option<&'static str>,
) -> Result<Response, Problem> {
    let file = std::fs::File::open(&path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => Problem::new(
            StatusCode::CONFLICT,
            missing.map_or_else(
                || {
                    format!(
                        "the session has no {} yet",
                        path.file_name().unwrap_or_default().to_string_lossy()
                    )
                },
                str::to_string,
            ),
        ),
        _ => Problem::new(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    })?;
    let len = file.metadata().map(|m| m.len()).ok();
    let body = streamed(move |w| {
        let mut file = file;
        // Only the bytes there when the request came: a live log keeps growing.
        match len {
            Some(n) => std::io::copy(&mut std::io::Read::take(&mut file, n), w).map(|_| ()),
            None => std::io::copy(&mut file, w).map(|_| ()),
        }
    });
    let mut r = Response::new(body);
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(mime));
    if let Some(n) = len {
        h.insert(header::CONTENT_LENGTH, HeaderValue::from(n));
    }
    Ok(r)
}

/// The map in the standard 3DGS PLY layout: a live session's current map, a finished one's
/// saved `map.ply`; streamed, not buffered whole.
#[utoipa::path(get, path = "/v1/sessions/{id}/map.ply", tag = "results", params(("id" = String, Path, description = "The session id")), security(("bearer" = [])), responses(
    (status = 200, description = "The map as a standard 3DGS binary PLY, streamed", content_type = "application/octet-stream"),
    (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Nothing to serve yet", body = ProblemBody, content_type = "application/problem+json")))]
async fn map_ply(AuthorizedSession(s): AuthorizedSession) -> Result<Response, Problem> {
    const PLY: &str = "application/octet-stream";
    match s.live_map().await {
        Some(gaussians) => {
            let gaussians = gaussians?;
            let body = streamed(move |w| {
                crate::splat::ply::write_ply(w, &gaussians)
                    .map_err(|e| std::io::Error::other(e.to_string()))
            });
            Ok(([(header::CONTENT_TYPE, PLY)], body).into_response())
        }
        None => file_response(s.files().map(), PLY, None).await,
    }
}

/// The far field composited behind the map (the sky, the view through a window: what has no
/// depth) as an equirectangular panorama in the world frame (the first camera's axes):
/// longitude `atan2(x, z)` along the width from −π at column 0 (so the centre column looks
/// along +z), the polar angle from up (−y) down the height; a live session's current one, a
/// finished one's saved `far_field.png`. `map.ply` does not hold it.
#[utoipa::path(get, path = "/v1/sessions/{id}/far_field.png", tag = "results", params(("id" = String, Path, description = "The session id")), security(("bearer" = [])), responses(
    (status = 200, description = "The far field as an 8-bit RGB equirectangular PNG", content_type = "image/png"),
    (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "The session has no far field (monocular, or turned off), or no saved one", body = ProblemBody, content_type = "application/problem+json")))]
async fn far_field_png(AuthorizedSession(s): AuthorizedSession) -> Result<Response, Problem> {
    const PNG: &str = "image/png";
    match s.live_far_field().await {
        Some(Some(Err(e))) => Err(Problem::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("reading the far field from the GPU: {e}"),
        )),
        Some(Some(Ok(img))) => {
            let png = encoded(
                move |out| img.write_to(out, ::image::ImageFormat::Png),
                "the far field",
            )
            .await?;
            Ok(([(header::CONTENT_TYPE, PNG)], png).into_response())
        }
        Some(None) => Err(Problem::new(
            StatusCode::CONFLICT,
            "the session has no far field (monocular sessions and sessions with the far \
             field turned off have none)",
        )),
        None => {
            file_response(
                s.files().far_field(),
                PNG,
                Some(
                    "the session saved no far field (monocular sessions and sessions with the \
                     far field turned off have none, nor do sessions cut short)",
                ),
            )
            .await
        }
    }
}

/// The session's MCAP log as it is on disk now (a live session's log has no footer yet;
/// MCAP readers read it up to its last complete chunk).
#[utoipa::path(get, path = "/v1/sessions/{id}/log.mcap", tag = "results", params(("id" = String, Path, description = "The session id")), security(("bearer" = [])), responses(
    (status = 200, description = "The session's MCAP log (Foxglove protobuf schemas) as on disk now", content_type = "application/octet-stream"),
    (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json"), (status = 409, description = "Nothing to serve yet", body = ProblemBody, content_type = "application/problem+json")))]
async fn log_mcap(AuthorizedSession(s): AuthorizedSession) -> Result<Response, Problem> {
    file_response(s.files().session_log(), "application/octet-stream", None).await
}

/// Server-sent events from now on: `frame` per processed frame (pose camera-to-world,
/// keyframe flag, tracking source, Gaussians, queue depth, worker time, anchor keyframe,
/// mapping lag), `keyframes_updated` after it when mapping (behind tracking) moved keyframes
/// (their new poses, as `FrameResultJson.keyframes_updated`), `loop` when mapping closed a
/// loop (poses and map corrected: the correction's time and the loop counts), `keyframe`
/// after a keyframe frame, `lagged` when this watcher fell behind and skipped events, and
/// `end` (the session's final state) last, after a last `keyframes_updated` with every
/// keyframe's final pose when the session closed (keyframes mapped at close included; its
/// `mapped_indices` lists those). A finished session sends `end` at once.
#[utoipa::path(get, path = "/v1/sessions/{id}/events", tag = "results", params(("id" = String, Path, description = "The session id")), security(("bearer" = [])), responses(
    (status = 200, description = "Server-sent events: frame, keyframes_updated, loop, keyframe, lagged, end; each event's `event:` is the tag of SessionEventJson and its `data:` the JSON of that variant's payload", body = SessionEventJson, content_type = "text/event-stream"),
    (status = 401, description = "No token or API key", body = ProblemBody, content_type = "application/problem+json"), (status = 403, description = "A token of another session", body = ProblemBody, content_type = "application/problem+json"), (status = 404, description = "No such session", body = ProblemBody, content_type = "application/problem+json")))]
async fn events(AuthorizedSession(s): AuthorizedSession) -> Result<Response, Problem> {
    use axum::response::sse::{Event, KeepAlive, Sse};
    use tokio::sync::broadcast::error::RecvError;
    use SessionEventJson as E;
    let (tx, rx) = mpsc::channel::<Result<Event, std::convert::Infallible>>(16);
    let watch = s.watch();
    let state = s.snapshot().state;
    tokio::spawn(async move {
        // Sends `ev`; false once the watcher has gone.
        let send = |ev: E| {
            let tx = tx.clone();
            async move {
                let (name, data) = ev.name_and_data();
                tx.send(Ok(Event::default().event(name).data(data)))
                    .await
                    .is_ok()
            }
        };
        let Some(mut rx) = watch else {
            send(E::End(schema::EndEventJson { state })).await;
            return;
        };
        loop {
            let events = match rx.recv().await {
                Ok(super::session::SessionEvent::Frame(r)) => {
                    let mut events = vec![E::Frame(schema::FrameEventJson::from(r.as_ref()))];
                    // Mapping behind tracking moved keyframes (and the frames that follow them).
                    if let Some(u) = FrameResultJson::from(r.as_ref()).keyframes_updated {
                        events.push(E::KeyframesUpdated(u));
                    }
                    if let Some(ms) = r.loop_correction_ms {
                        events.push(E::Loop(schema::LoopEventJson {
                            sequence: r.sequence,
                            correction_ms: ms,
                            loops: r.loops,
                        }));
                    }
                    if r.output.keyframe {
                        events.push(E::Keyframe(schema::KeyframeEventJson {
                            sequence: r.sequence,
                            gaussians: r.gaussians,
                        }));
                    }
                    events
                }
                Ok(super::session::SessionEvent::KeyframesUpdated(u)) => {
                    vec![E::KeyframesUpdated(schema::KeyframesUpdatedJson::from(
                        u.as_ref(),
                    ))]
                }
                Ok(super::session::SessionEvent::Ended(state)) => {
                    send(E::End(schema::EndEventJson { state })).await;
                    return;
                }
                Err(RecvError::Lagged(n)) => {
                    vec![E::Lagged(schema::LaggedEventJson { skipped: n })]
                }
                Err(RecvError::Closed) => return,
            };
            for ev in events {
                if !send(ev).await {
                    return;
                }
            }
        }
    });
    Ok(Sse::new(ReceiverStream::new(rx))
        .keep_alive(KeepAlive::default())
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each event is named by its tag and carries its payload's fields as the data, the
    /// frame's pose flattened beside them (the wire format the ad-hoc JSON had).
    #[test]
    fn events_are_named_by_their_tag_with_their_payload_as_data() {
        let (name, data) =
            SessionEventJson::Lagged(schema::LaggedEventJson { skipped: 3 }).name_and_data();
        assert_eq!(
            (name.as_str(), data.as_str()),
            ("lagged", r#"{"skipped":3}"#)
        );
        let end = SessionEventJson::End(schema::EndEventJson {
            state: super::super::session::SessionState::Closed,
        });
        assert_eq!(end.name_and_data().1, r#"{"state":"closed"}"#);
        let frame = SessionEventJson::Frame(schema::FrameEventJson {
            pose: schema::PoseJson::new(1.5, &Se3::IDENTITY),
            sequence: 7,
            keyframe: true,
            tracking: "keyframe".into(),
            gaussians: 10,
            map_full: false,
            queue_depth: 1,
            processing_ms: 2.0,
            anchor_index: 4,
            mapping_lag: 0,
            keyframes_from_held: Vec::new(),
        });
        let (name, data) = frame.name_and_data();
        let v: serde_json::Value = serde_json::from_str(&data).unwrap();
        assert_eq!(name, "frame");
        let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        keys.sort();
        assert_eq!(
            keys,
            [
                "anchor_index",
                "gaussians",
                "keyframe",
                "map_full",
                "mapping_lag",
                "position",
                "processing_ms",
                "quaternion_xyzw",
                "queue_depth",
                "sequence",
                "timestamp",
                "tracking"
            ]
        );
        assert_eq!(v["timestamp"], 1.5);
    }

    fn enc(accept: &str) -> Option<Encoding> {
        let mut h = HeaderMap::new();
        h.insert(header::ACCEPT, HeaderValue::from_str(accept).unwrap());
        encoding(&h)
    }

    /// `Accept` weights decide (issue 36: `image/png;q=0, image/jpeg` got PNG).
    #[test]
    fn accept_weights_choose_the_encoding() {
        assert!(enc("image/png;q=0, image/jpeg") == Some(Encoding::Jpeg));
        assert!(enc("image/jpeg") == Some(Encoding::Jpeg));
        assert!(enc("image/png") == Some(Encoding::Png));
        assert!(enc("image/jpeg;q=0.9, image/png;q=0.5") == Some(Encoding::Jpeg));
        assert!(enc("image/*;q=0.5, image/jpeg;q=0.6") == Some(Encoding::Jpeg));
        assert!(enc("image/*") == Some(Encoding::Png));
        assert!(enc("*/*") == Some(Encoding::Png));
        assert!(enc("IMAGE/JPEG ; Q=1") == Some(Encoding::Jpeg));
        // The most specific range wins even when it comes last.
        assert!(enc("*/*;q=1, image/png;q=0") == Some(Encoding::Jpeg));
        assert!(enc("text/html").is_none());
        assert!(enc("image/png;q=0, image/jpeg;q=0").is_none());
        assert!(encoding(&HeaderMap::new()) == Some(Encoding::Png));
    }
}
