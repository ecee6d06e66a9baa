//! REST under `/v1`: JSON in and out except scan bodies, errors as RFC 9457
//! problem documents, listings by cursor. Handlers only translate; the
//! work is the service's. The OpenAPI document comes from these handlers'
//! annotations ([`ApiDoc`]) and is served at `/openapi.json`.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::Router;
use axum::body::Bytes;
use axum::extract::{
    DefaultBodyLimit, FromRequest, Multipart, Path as UrlPath, Query, Request, State,
};
use axum::http::{StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::{Deserialize, Serialize};
use utoipa::{OpenApi, ToSchema};

use super::App;
use crate::descriptor::DescriptorKind;
use crate::error::Error;
use crate::io::Format;
use crate::pose::Pose;
use crate::sensor::SensorPreset;
use crate::service::{
    KeyframeEntry, KeyframeSummary, MapSummary, MapTracks, Paging as PageRequest, Prior,
    QueryAnswer, QueryRecord, Relocalization, Relocalized, ScanBytes, Session,
};

type AppState = Arc<App>;

/// A failed request, as `application/problem+json`.
#[derive(Debug)]
pub struct Problem(StatusCode, String);

/// RFC 9457's fields, as sent.
#[derive(Serialize, ToSchema)]
pub struct ProblemDoc {
    #[serde(rename = "type")]
    kind: String,
    title: String,
    status: u16,
    detail: String,
}

/// The status an error means on the wire, once for REST.
pub fn status_of(e: &Error) -> StatusCode {
    match e {
        Error::InvalidArgument(_) | Error::Malformed { .. } => StatusCode::BAD_REQUEST,
        Error::Unsupported { .. } => StatusCode::UNSUPPORTED_MEDIA_TYPE,
        Error::NotFound(_) => StatusCode::NOT_FOUND,
        Error::AlreadyExists(_) | Error::Conflict(_) => StatusCode::CONFLICT,
        Error::Exhausted(_) => StatusCode::TOO_MANY_REQUESTS,
        Error::StorageFull(_) => StatusCode::INSUFFICIENT_STORAGE,
        Error::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
        Error::DeadlineExceeded(_) => StatusCode::GATEWAY_TIMEOUT,
        Error::Io { .. }
        | Error::Store(_)
        | Error::Model(_)
        | Error::Internal(_)
        | Error::SchemaTooNew { .. } => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

impl From<Error> for Problem {
    fn from(e: Error) -> Self {
        Problem(status_of(&e), e.to_string())
    }
}

fn bad(detail: impl Into<String>) -> Problem {
    Problem(StatusCode::BAD_REQUEST, detail.into())
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let doc = ProblemDoc {
            kind: "about:blank".into(),
            title: self.0.canonical_reason().unwrap_or("error").into(),
            status: self.0.as_u16(),
            detail: self.1,
        };
        let body = serde_json::to_string(&doc).unwrap_or_default();
        (
            self.0,
            [(header::CONTENT_TYPE, "application/problem+json")],
            body,
        )
            .into_response()
    }
}

type Reply = Result<Response, Problem>;

/// Runs CPU-heavy service work through [`App::run`].
async fn blocking<T: Send + 'static>(
    app: &App,
    f: impl FnOnce() -> crate::error::Result<T> + Send + 'static,
) -> Result<T, Problem> {
    app.run(f).await.map_err(Problem::from)
}

/// A scan from a request, unread: a raw body in the format its
/// `Content-Type` names, or a `multipart/form-data` part named `scan` (its
/// own content type or file name says the format). Other text parts come
/// back as fields, so a form may carry `pose` and `time` too. The bytes
/// are parsed under a permit, off the runtime ([`App::run`]).
async fn scan_of(req: Request) -> Result<(ScanBytes, HashMap<String, String>), Problem> {
    let kind = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("")
        .to_string();
    if kind.starts_with("multipart/form-data") {
        let mut form = Multipart::from_request(req, &())
            .await
            .map_err(|e| bad(format!("multipart: {e}")))?;
        let (mut scan, mut fields) = (None, HashMap::new());
        while let Some(part) = form
            .next_field()
            .await
            .map_err(|e| bad(format!("multipart: {e}")))?
        {
            let name = part.name().unwrap_or("").to_string();
            if name == "scan" {
                let format = match part.file_name().map(std::path::Path::new) {
                    Some(f) if f.extension().is_some() => Format::from_path(f)?,
                    _ => Format::from_media(part.content_type().unwrap_or(""))?,
                };
                let bytes = part
                    .bytes()
                    .await
                    .map_err(|e| bad(format!("multipart: {e}")))?;
                scan = Some(ScanBytes { format, bytes });
            } else {
                let text = part
                    .text()
                    .await
                    .map_err(|e| bad(format!("multipart: {e}")))?;
                fields.insert(name, text);
            }
        }
        let scan = scan.ok_or_else(|| bad("the form has no part named \"scan\""))?;
        return Ok((scan, fields));
    }
    let format = Format::from_media(&kind)?;
    let bytes = Bytes::from_request(req, &())
        .await
        .map_err(|e| Problem(e.status(), format!("body: {e}")))?;
    Ok((ScanBytes { format, bytes }, HashMap::new()))
}

/// A count from the query string, if given.
fn count_of(q: &HashMap<String, String>, key: &str) -> Result<Option<usize>, Problem> {
    q.get(key)
        .map(|v| {
            v.parse()
                .map_err(|_| bad(format!("{key} = {v:?} is not a count")))
        })
        .transpose()
}

/// Every JSON body refuses fields it does not know, naming them and the
/// fields it takes: a typo, or a newer client's field, must not be
/// dropped in silence (`{"frame": "odometry"}` once answered 200).
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewMap {
    name: String,
    /// `hdl64` (default), `os1-128`, `os1-32`, `vlp16` or `at128`.
    sensor: Option<String>,
    /// The global descriptor: `ring` or `scan-context` (the server's
    /// default, ring, when absent).
    descriptor: Option<String>,
}

#[derive(Deserialize, Default, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewSession {
    #[serde(default)]
    source: String,
    /// `map` (the poses are in the map frame, the default) or `odometry`
    /// (the drive's own frame: anchored when the session completes).
    frame: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct LoopClosuresPage {
    loop_closures: Vec<crate::service::LoopClosure>,
    next_cursor: Option<String>,
}

/// The loop-closure listing's parameters.
#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ClosuresOf {
    /// Only this session's (every odometry session's when absent).
    session: Option<u64>,
}

#[derive(Serialize, ToSchema)]
pub struct MapsPage {
    maps: Vec<MapSummary>,
    next_cursor: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct SessionsPage {
    sessions: Vec<Session>,
    next_cursor: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct QueriesPage {
    queries: Vec<QueryRecord>,
    next_cursor: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct SessionCreated {
    session: u64,
}

#[derive(Serialize, ToSchema)]
pub struct KeyframeCreated {
    keyframe: u64,
    /// The stored record's fingerprint, to check it later byte for byte.
    digest: String,
}

#[derive(Serialize, ToSchema)]
pub struct KeyframesPage {
    keyframes: Vec<KeyframeEntry>,
    next_cursor: Option<String>,
}

/// `?sensor=`: the LiDAR that saw a query's scan, when the request names it.
fn sensor_of(q: &HashMap<String, String>) -> std::result::Result<Option<SensorPreset>, Error> {
    q.get("sensor").map(|s| SensorPreset::named(s)).transpose()
}

/// A scan file's bytes, as the request body.
#[derive(ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)] // a schema, never built
pub struct ScanBody(Vec<u8>);

/// A scan as a form: the file in a part named `scan` (its content type or
/// file name gives the format); keyframe uploads may put `pose` and `time` here too.
#[derive(ToSchema)]
#[allow(dead_code)] // a schema, never built
pub struct ScanForm {
    #[schema(value_type = String, format = Binary)]
    scan: Vec<u8>,
    pose: Option<String>,
    time: Option<f64>,
}

/// Paging parameters of every listing.
#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct Paging {
    /// Items a page (1 to 1000, default 100).
    limit: Option<usize>,
    /// The previous page's `next_cursor`.
    cursor: Option<String>,
}

impl Paging {
    fn request(&self) -> PageRequest {
        PageRequest::new(self.limit, self.cursor.as_deref())
    }
}

/// A keyframe listing's or lookup's parameters.
#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct Verify {
    /// Hash each keyframe's stored bytes as read now, and say whether they
    /// still have the digest written with them (`verified`); without it,
    /// the digest written with them, and no payload is read for a listing.
    #[serde(default)]
    verify: bool,
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "placemap",
        description = "LiDAR place recognition and relocalization map server"
    ),
    paths(
        healthz,
        readyz,
        metrics,
        create_map,
        list_maps,
        get_map,
        delete_map,
        create_session,
        list_sessions,
        get_session,
        anchor_session,
        list_loop_closures,
        add_keyframe,
        list_keyframes,
        complete_session,
        get_keyframe,
        query,
        relocalize,
        tracks,
        queries
    ),
    components(schemas(ProblemDoc))
)]
pub struct ApiDoc;

/// The OpenAPI document, as served and as committed in `openapi.json`.
pub fn openapi_json() -> String {
    ApiDoc::openapi().to_pretty_json().unwrap_or_default()
}

pub fn router(app: AppState) -> Router {
    Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route(
            "/openapi.json",
            get(|| async { ([(header::CONTENT_TYPE, "application/json")], openapi_json()) }),
        )
        .route("/v1/maps", post(create_map).get(list_maps))
        .route("/v1/maps/{map}", get(get_map).delete(delete_map))
        .route(
            "/v1/maps/{map}/sessions",
            post(create_session).get(list_sessions),
        )
        .route("/v1/maps/{map}/sessions/{session}", get(get_session))
        .route(
            "/v1/maps/{map}/sessions/{session}/anchor",
            post(anchor_session),
        )
        .route("/v1/maps/{map}/loop-closures", get(list_loop_closures))
        .route(
            "/v1/maps/{map}/sessions/{session}/keyframes",
            post(add_keyframe).get(list_keyframes),
        )
        .route(
            "/v1/maps/{map}/sessions/{session}/complete",
            post(complete_session),
        )
        .route("/v1/maps/{map}/keyframes/{id}", get(get_keyframe))
        .route("/v1/maps/{map}/query", post(query))
        .route("/v1/maps/{map}/relocalize", post(relocalize))
        .route("/v1/maps/{map}/tracks", get(tracks))
        .route("/v1/queries", get(queries))
        .merge(super::dashboard::routes())
        .fallback(|| async { Problem(StatusCode::NOT_FOUND, "no such route".into()) })
        .layer(middleware::from_fn(rejections_as_problems))
        .layer(middleware::from_fn_with_state(app.clone(), authorize))
        .layer(middleware::from_fn_with_state(app.clone(), observe))
        .layer(DefaultBodyLimit::max(app.config.max_message_bytes))
        .with_state(app)
}

/// API keys: a route says what it needs (health, readiness, metrics and
/// the API description are open); 401 without a known key, 403 for a read
/// key on a write.
async fn authorize(State(app): State<AppState>, req: Request, next: Next) -> Response {
    use super::auth::{Denied, rest_access};
    let need = rest_access(req.method(), req.uri().path());
    let header = req
        .headers()
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok());
    match app.config.auth.check(header, need) {
        Ok(()) => next.run(req).await,
        Err(Denied::Unauthenticated) => {
            let mut r = Problem(
                StatusCode::UNAUTHORIZED,
                "an API key is required: Authorization: Bearer KEY".into(),
            )
            .into_response();
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer"),
            );
            r
        }
        Err(Denied::Forbidden) => {
            Problem(StatusCode::FORBIDDEN, "this key may only read".into()).into_response()
        }
    }
}

/// Every error answer is a problem document, the extractors' rejections
/// too: a query string that does not parse, a path segment that is not a
/// number, a body over the limit and a method a route does not take are
/// answered by axum in plain text, and `GET /v1/queries?limit=99…9` once
/// came back as `text/plain` "Failed to deserialize query string". One
/// layer turns each into RFC 9457's form, its status and text kept, so a
/// future extractor is covered without a wrapper of its own.
async fn rejections_as_problems(req: Request, next: Next) -> Response {
    let res = next.run(req).await;
    let is_problem = res
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(b"application/problem+json"));
    if !(res.status().is_client_error() || res.status().is_server_error()) || is_problem {
        return res;
    }
    let (parts, body) = res.into_parts();
    let text = axum::body::to_bytes(body, 64 << 10)
        .await
        .unwrap_or_default();
    let mut detail = String::from_utf8_lossy(&text).trim().to_string();
    if detail.is_empty() {
        detail = parts
            .status
            .canonical_reason()
            .unwrap_or("error")
            .to_string();
    }
    let mut problem = Problem(parts.status, detail).into_response();
    // keep what the answer said beside its body (Allow on a 405)
    for (name, value) in &parts.headers {
        if name != header::CONTENT_TYPE && name != header::CONTENT_LENGTH {
            problem.headers_mut().insert(name.clone(), value.clone());
        }
    }
    problem
}

/// Counts and times every request, by its route template.
async fn observe(State(app): State<AppState>, req: Request, next: Next) -> Response {
    let t = Instant::now();
    let op = req
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or_else(
            || "unmatched".to_string(),
            |p| format!("{} {}", req.method(), p.as_str()),
        );
    let res = next.run(req).await;
    let status = res.status().as_u16().to_string();
    app.metrics
        .observe("rest", &op, &status, t.elapsed().as_secs_f64());
    res
}

/// Liveness: the process answers.
#[utoipa::path(get, path = "/healthz", responses((status = 200, body = String)))]
async fn healthz() -> &'static str {
    "ok"
}

/// Readiness: the store is open and the indexes rebuilt (both happen
/// before the bind), and the relocalization workers are alive; 503 if not.
#[utoipa::path(get, path = "/readyz", responses((status = 200, body = String), (status = 503, body = ProblemDoc, content_type = "application/problem+json")))]
async fn readyz(State(app): State<AppState>) -> Reply {
    Ok(app.ready()?.into_response())
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", responses((status = 200, body = String, content_type = "text/plain")))]
async fn metrics(State(app): State<AppState>) -> Response {
    (
        [(header::CONTENT_TYPE, super::metrics::CONTENT_TYPE)],
        app.metrics.render(&app.service),
    )
        .into_response()
}

/// Creates a map.
#[utoipa::path(post, path = "/v1/maps", request_body = NewMap,
    responses((status = 201, body = MapSummary), (status = 409, body = ProblemDoc, content_type = "application/problem+json"), (status = 400, body = ProblemDoc, content_type = "application/problem+json"), (status = 507, body = ProblemDoc, content_type = "application/problem+json", description = "the disk is within its reserve")))]
async fn create_map(State(app): State<AppState>, body: Bytes) -> Reply {
    let m: NewMap = serde_json::from_slice(&body).map_err(|e| bad(format!("map body: {e}")))?;
    let s = app.service.clone();
    let descriptor = m
        .descriptor
        .as_deref()
        .map(DescriptorKind::parse)
        .transpose()?;
    let made = blocking(&app, move || {
        s.create_map_with(&m.name, m.sensor.as_deref(), descriptor)
    })
    .await?;
    Ok((StatusCode::CREATED, Json(made)).into_response())
}

/// Lists maps by name.
#[utoipa::path(get, path = "/v1/maps", params(Paging), responses((status = 200, body = MapsPage)))]
async fn list_maps(State(app): State<AppState>, Query(p): Query<Paging>) -> Reply {
    let page = app.service.maps_page(&p.request())?;
    Ok(Json(MapsPage {
        maps: page.items,
        next_cursor: page.next_cursor,
    })
    .into_response())
}

#[utoipa::path(get, path = "/v1/maps/{map}", params(("map" = String, Path, description = "map name")), responses((status = 200, body = MapSummary), (status = 404, body = ProblemDoc, content_type = "application/problem+json")))]
async fn get_map(State(app): State<AppState>, UrlPath(map): UrlPath<String>) -> Reply {
    Ok(Json(app.service.map(&map)?).into_response())
}

/// Deletes a map with its sessions and keyframes.
#[utoipa::path(delete, path = "/v1/maps/{map}", params(("map" = String, Path, description = "map name")), responses((status = 204), (status = 404, body = ProblemDoc, content_type = "application/problem+json")))]
async fn delete_map(State(app): State<AppState>, UrlPath(map): UrlPath<String>) -> Reply {
    let s = app.service.clone();
    blocking(&app, move || s.delete_map(&map)).await?;
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// Opens an upload session; its keyframes are indexed when it completes.
#[utoipa::path(post, path = "/v1/maps/{map}/sessions", params(("map" = String, Path, description = "map name")), request_body(content = Option<NewSession>),
    responses((status = 201, body = SessionCreated), (status = 404, body = ProblemDoc, content_type = "application/problem+json"), (status = 507, body = ProblemDoc, content_type = "application/problem+json", description = "the disk is within its reserve")))]
async fn create_session(
    State(app): State<AppState>,
    UrlPath(map): UrlPath<String>,
    body: Bytes,
) -> Reply {
    let new: NewSession = if body.is_empty() {
        NewSession::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| bad(format!("session body: {e}")))?
    };
    let frame = crate::store::Frame::named(new.frame.as_deref())?;
    let s = app.service.clone();
    let session = blocking(&app, move || s.start_session_in(&map, &new.source, frame)).await?;
    Ok((
        StatusCode::CREATED,
        Json(SessionCreated {
            session: session.id,
        }),
    )
        .into_response())
}

/// One session: its frame and, for an odometry session, its anchoring.
#[utoipa::path(get, path = "/v1/maps/{map}/sessions/{session}", params(("map" = String, Path, description = "map name"), ("session" = u64, Path, description = "session id")),
    responses((status = 200, body = Session), (status = 404, body = ProblemDoc, content_type = "application/problem+json")))]
async fn get_session(
    State(app): State<AppState>,
    UrlPath((map, session)): UrlPath<(String, u64)>,
) -> Reply {
    let s = app.service.clone();
    let found = blocking(&app, move || s.session(&map, session)).await?;
    Ok(Json(Session::from(found)).into_response())
}

/// Anchors an unanchored (or failed) odometry session again, in the
/// background: answered at once with the session, its anchor pending.
#[utoipa::path(post, path = "/v1/maps/{map}/sessions/{session}/anchor", params(("map" = String, Path, description = "map name"), ("session" = u64, Path, description = "session id")),
    responses((status = 202, body = Session), (status = 404, body = ProblemDoc, content_type = "application/problem+json"),
              (status = 409, body = ProblemDoc, content_type = "application/problem+json", description = "a map-frame session, one still uploading, one anchored already, or one being anchored")))]
async fn anchor_session(
    State(app): State<AppState>,
    UrlPath((map, session)): UrlPath<(String, u64)>,
) -> Reply {
    let s = app.service.clone();
    let queued = blocking(&app, move || s.request_anchor(&map, session)).await?;
    Ok((StatusCode::ACCEPTED, Json(Session::from(queued))).into_response())
}

/// The loop closures anchoring found, kept or not, by session.
#[utoipa::path(get, path = "/v1/maps/{map}/loop-closures", params(("map" = String, Path, description = "map name"), ClosuresOf, Paging),
    responses((status = 200, body = LoopClosuresPage), (status = 404, body = ProblemDoc, content_type = "application/problem+json")))]
async fn list_loop_closures(
    State(app): State<AppState>,
    UrlPath(map): UrlPath<String>,
    Query(of): Query<ClosuresOf>,
    Query(p): Query<Paging>,
) -> Reply {
    let s = app.service.clone();
    let page = blocking(&app, move || {
        s.loop_closures(&map, of.session, &p.request())
    })
    .await?;
    Ok(Json(LoopClosuresPage {
        loop_closures: page.items,
        next_cursor: page.next_cursor,
    })
    .into_response())
}

#[utoipa::path(get, path = "/v1/maps/{map}/sessions", params(("map" = String, Path, description = "map name"), Paging),
    responses((status = 200, body = SessionsPage), (status = 404, body = ProblemDoc, content_type = "application/problem+json")))]
async fn list_sessions(
    State(app): State<AppState>,
    UrlPath(map): UrlPath<String>,
    Query(p): Query<Paging>,
) -> Reply {
    let s = app.service.clone();
    let page = blocking(&app, move || s.sessions_page(&map, &p.request())).await?;
    Ok(Json(SessionsPage {
        sessions: page.items,
        next_cursor: page.next_cursor,
    })
    .into_response())
}

/// Adds a keyframe: the body is the scan, `pose` the LiDAR pose in the map
/// frame (KITTI's 12 numbers). Answered once the keyframe is durable.
#[utoipa::path(post, path = "/v1/maps/{map}/sessions/{session}/keyframes",
    params(("map" = String, Path, description = "map name"), ("session" = u64, Path, description = "session id"), ("pose" = String, Query, description = "r11,r12,r13,t1,r21,r22,r23,t2,r31,r32,r33,t3"),
           ("time" = Option<f64>, Query, description = "timestamp (s)")),
    request_body(description = "The scan: a KITTI .bin, PCD or PLY file's bytes, or a form with a `scan` part", content(
        (ScanBody = "application/octet-stream"), (ScanBody = "application/x-pcd"),
        (ScanBody = "application/x-ply"), (ScanForm = "multipart/form-data"))),
    responses((status = 201, body = KeyframeCreated), (status = 400, body = ProblemDoc, content_type = "application/problem+json"),
              (status = 404, body = ProblemDoc, content_type = "application/problem+json"), (status = 415, body = ProblemDoc, content_type = "application/problem+json"), (status = 507, body = ProblemDoc, content_type = "application/problem+json", description = "the disk is within its reserve")))]
async fn add_keyframe(
    State(app): State<AppState>,
    UrlPath((map, session)): UrlPath<(String, u64)>,
    Query(mut q): Query<HashMap<String, String>>,
    req: Request,
) -> Reply {
    let (scan, form) = scan_of(req).await?;
    q.extend(form);
    let pose = q
        .get("pose")
        .ok_or_else(|| bad("pose=r11,r12,r13,t1,r21,r22,r23,t2,r31,r32,r33,t3 is required"))?;
    let pose = Pose::parse_numbers(pose, "pose")?;
    let time: f64 = match q.get("time") {
        None => 0.0,
        Some(t) => t.parse().map_err(|_| bad(format!("time = {t:?}")))?,
    };
    let s = app.service.clone();
    let added = blocking(&app, move || {
        s.add_keyframe_scan(&map, session, &scan, pose, time)
    })
    .await?;
    app.metrics.keyframe_ingested();
    Ok((
        StatusCode::CREATED,
        Json(KeyframeCreated {
            keyframe: added.id,
            digest: added.digest,
        }),
    )
        .into_response())
}

/// A session's keyframes, by id: time, fingerprint, and whether indexed.
#[utoipa::path(get, path = "/v1/maps/{map}/sessions/{session}/keyframes",
    params(("map" = String, Path, description = "map name"), ("session" = u64, Path, description = "session id"), Paging, Verify),
    responses((status = 200, body = KeyframesPage), (status = 404, body = ProblemDoc, content_type = "application/problem+json")))]
async fn list_keyframes(
    State(app): State<AppState>,
    UrlPath((map, session)): UrlPath<(String, u64)>,
    Query(p): Query<Paging>,
    Query(v): Query<Verify>,
) -> Reply {
    let s = app.service.clone();
    let page = blocking(&app, move || {
        s.session_keyframes(&map, session, &p.request(), v.verify)
    })
    .await?;
    Ok(Json(KeyframesPage {
        keyframes: page.items,
        next_cursor: page.next_cursor,
    })
    .into_response())
}

/// Completes a session: its keyframes enter the index.
#[utoipa::path(post, path = "/v1/maps/{map}/sessions/{session}/complete", params(("map" = String, Path, description = "map name"), ("session" = u64, Path, description = "session id")),
    responses((status = 200, body = Session), (status = 404, body = ProblemDoc, content_type = "application/problem+json"), (status = 507, body = ProblemDoc, content_type = "application/problem+json", description = "the disk is within its reserve")))]
async fn complete_session(
    State(app): State<AppState>,
    UrlPath((map, session)): UrlPath<(String, u64)>,
) -> Reply {
    let s = app.service.clone();
    let done = blocking(&app, move || s.complete_session(&map, session)).await?;
    Ok(Json(Session::from(done)).into_response())
}

#[utoipa::path(get, path = "/v1/maps/{map}/keyframes/{id}", params(("map" = String, Path, description = "map name"), ("id" = u64, Path, description = "keyframe id"), Verify),
    responses((status = 200, body = KeyframeSummary), (status = 404, body = ProblemDoc, content_type = "application/problem+json")))]
async fn get_keyframe(
    State(app): State<AppState>,
    UrlPath((map, id)): UrlPath<(String, u64)>,
    Query(v): Query<Verify>,
) -> Reply {
    let s = app.service.clone();
    Ok(Json(blocking(&app, move || s.keyframe_with(&map, id, v.verify)).await?).into_response())
}

/// The top-k places for a scan.
#[utoipa::path(post, path = "/v1/maps/{map}/query", params(("map" = String, Path, description = "map name"), ("k" = Option<usize>, Query, description = "1 to 100, default 5"),
           ("sensor" = Option<String>, Query, description = "the LiDAR that saw the scan: hdl64, os1-128, os1-32, vlp16 or at128; inferred from the scan when absent")),
    request_body(description = "The scan: a KITTI .bin, PCD or PLY file's bytes, or a form with a `scan` part", content(
        (ScanBody = "application/octet-stream"), (ScanBody = "application/x-pcd"),
        (ScanBody = "application/x-ply"), (ScanForm = "multipart/form-data"))),
    responses((status = 200, body = QueryAnswer), (status = 400, body = ProblemDoc, content_type = "application/problem+json"), (status = 404, body = ProblemDoc, content_type = "application/problem+json")))]
async fn query(
    State(app): State<AppState>,
    UrlPath(map): UrlPath<String>,
    Query(q): Query<HashMap<String, String>>,
    req: Request,
) -> Reply {
    let k = count_of(&q, "k")?;
    let sensor = sensor_of(&q)?;
    let (scan, _) = scan_of(req).await?;
    let s = app.service.clone();
    let answer = blocking(&app, move || {
        let cloud = s.read_scan(scan.format, &scan.bytes)?;
        s.query_seen(&map, &cloud, k, sensor)
    })
    .await?;
    Ok(Json(answer).into_response())
}

/// The scan's 6-DoF pose in the map frame, with a confidence. An optional
/// `prior` (12 numbers) and `radius` (m) narrow the search.
#[utoipa::path(post, path = "/v1/maps/{map}/relocalize",
    params(("map" = String, Path, description = "map name"), ("k" = Option<usize>, Query, description = "1 to 100, default 5"),
           ("prior" = Option<String>, Query, description = "prior LiDAR pose in the map frame, 12 numbers"),
           ("radius" = Option<f64>, Query, description = "prior radius (m), default 25"),
           ("sensor" = Option<String>, Query, description = "the LiDAR that saw the scan: hdl64, os1-128, os1-32, vlp16 or at128; inferred from the scan when absent")),
    request_body(description = "The scan: a KITTI .bin, PCD or PLY file's bytes, or a form with a `scan` part", content(
        (ScanBody = "application/octet-stream"), (ScanBody = "application/x-pcd"),
        (ScanBody = "application/x-ply"), (ScanForm = "multipart/form-data"))),
    responses((status = 200, body = Relocalized), (status = 400, body = ProblemDoc, content_type = "application/problem+json"),
              (status = 404, body = ProblemDoc, content_type = "application/problem+json"), (status = 429, body = ProblemDoc, content_type = "application/problem+json")))]
async fn relocalize(
    State(app): State<AppState>,
    UrlPath(map): UrlPath<String>,
    Query(q): Query<HashMap<String, String>>,
    req: Request,
) -> Reply {
    let k = count_of(&q, "k")?;
    let prior = match q.get("prior") {
        None => None,
        Some(p) => Some(Prior {
            pose: Pose::parse_numbers(p, "prior")?,
            radius: q
                .get("radius")
                .map(|r| r.parse::<f64>().map_err(|_| bad(format!("radius = {r:?}"))))
                .transpose()?,
        }),
    };
    let sensor = sensor_of(&q)?;
    let (cloud, _) = scan_of(req).await?;
    let request = Relocalization {
        map,
        cloud,
        k,
        prior,
        sensor,
    };
    let answer: Relocalized = app.relocalize(request).await?;
    Ok(Json(answer).into_response())
}

/// Every session's keyframe positions in the map frame, for a bird's-eye
/// plot; thinned evenly to at most `max_points`.
#[utoipa::path(get, path = "/v1/maps/{map}/tracks",
    params(("map" = String, Path, description = "map name"), ("max_points" = Option<usize>, Query, description = "1 to 100000, default 5000")),
    responses((status = 200, body = MapTracks), (status = 400, body = ProblemDoc, content_type = "application/problem+json"), (status = 404, body = ProblemDoc, content_type = "application/problem+json")))]
async fn tracks(
    State(app): State<AppState>,
    UrlPath(map): UrlPath<String>,
    Query(q): Query<HashMap<String, String>>,
) -> Reply {
    let max_points = count_of(&q, "max_points")?;
    let s = app.service.clone();
    Ok(Json(blocking(&app, move || s.tracks(&map, max_points)).await?).into_response())
}

/// Recent queries and relocalizations, newest first.
#[utoipa::path(get, path = "/v1/queries", params(Paging), responses((status = 200, body = QueriesPage)))]
async fn queries(State(app): State<AppState>, Query(p): Query<Paging>) -> Reply {
    let s = app.service.clone();
    let page = blocking(&app, move || s.queries(&p.request())).await?;
    Ok(Json(QueriesPage {
        queries: page.items,
        next_cursor: page.next_cursor,
    })
    .into_response())
}
