//! REST transport (axum): decode, authorise, call [`crate::ops`], encode. Errors are RFC 7807
//! problem details (see [`crate::error::ApiError`]).

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Instant;

use axum::Json;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, MatchedPath, Path, Query, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use serde::Deserialize;
use serde_json::{Value, json};
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use utoipa::OpenApi;

use crate::error::{ApiError, ProblemDetails, decode_json, parse_json_text};
use crate::model::*;
use crate::ops::{self, Ctx, JobList, ListJobsQuery, ProcessList, ProcessSummary, RunList, SubmitRequest};
use crate::runs::{Run, RunBatch};

type AppState = Arc<Ctx>;
type ApiResult<T> = Result<T, ApiError>;

/// The REST router.
pub fn router(ctx: Arc<Ctx>) -> axum::Router {
    let limit = ctx.config.max_body_bytes;
    // The token is checked per method router with `route_layer`: after method routing, so a
    // method a route does not have gets its 405 (and an unknown path its 404) without a token,
    // as the OpenAPI document says.
    let auth = axum::middleware::from_fn_with_state(ctx.clone(), auth);
    let secured = |m: axum::routing::MethodRouter<AppState>| m.route_layer(auth.clone());
    axum::Router::new()
        .route("/processes", secured(get(list_processes)))
        .route("/processes/{process_id}", secured(get(get_process)))
        .route("/processes/{process_id}/execution", secured(post(execute)))
        .route("/jobs", secured(get(list_jobs)))
        .route("/jobs/{job_id}", secured(get(get_job).delete(delete_job)))
        .route("/jobs/{job_id}/cancel", secured(post(cancel_job)))
        .route("/jobs/{job_id}/results", secured(get(get_results)))
        .route("/jobs/{job_id}/results/grid.png", secured(get(get_grid_png)))
        .route("/jobs/{job_id}/results/grid.tif", secured(get(get_grid_tif)))
        .route("/jobs/{job_id}/results/grid.asc", secured(get(get_grid_asc)))
        .route("/jobs/{job_id}/results/grid.xyz", secured(get(get_grid_xyz)))
        .route("/jobs/{job_id}/results/grid/tiles/{col}/{row}", secured(get(get_grid_tile)))
        .route("/jobs/{job_id}/results/{output_id}", secured(get(get_result_output)))
        .route("/jobs/{job_id}/events", secured(get(job_events)))
        .route("/runs", secured(get(list_runs).post(create_run)))
        .route("/runs/import", secured(post(import_run)))
        .route("/runs/{run_id}", secured(get(get_run).delete(delete_run)))
        .route("/runs/{run_id}/data", secured(get(get_run_data)))
        .route("/runs/{run_id}/batches", secured(post(append_batch)))
        .route("/runs/{run_id}/close", secured(post(close_run)))
        .route("/runs/{run_id}/model", secured(get(get_run_model).put(set_run_model).delete(delete_run_model)))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics_text))
        .route("/openapi.json", get(openapi_json))
        .route("/openapi-3.0.json", get(openapi_3_0_json))
        .route("/conformance", get(conformance))
        // The browser view (crate::web): `/` for browsers, its assets under /ui/, no token.
        .route("/", get(root))
        .merge(crate::web::router())
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(limit))
        .layer(axum::middleware::from_fn(observe))
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .with_state(ctx)
}

/// `GET /`: the browser view's page when the client prefers HTML ([`crate::web::wants_html`]),
/// else the OGC landing page (open, like the OpenAPI document).
#[utoipa::path(get, path = "/", tag = "ogc",
    params(("f" = Option<String>, Query, description = "`json` (default) or `html` (the browser view; also for Accept: text/html)")),
    responses((status = 200, body = crate::ogc::LandingPage, description = "links: service-desc, conformance, processes, jobs")))]
async fn root(req: Request) -> Response {
    if crate::web::wants_html(req.headers(), req.uri().query()) {
        return crate::web::index(req.headers());
    }
    Json(crate::ogc::landing_page(crate::ogc::request_base(req.headers()).as_deref())).into_response()
}

#[utoipa::path(get, path = "/conformance", tag = "ogc", responses((status = 200, body = crate::ogc::Conformance)))]
async fn conformance() -> Json<crate::ogc::Conformance> {
    Json(crate::ogc::conformance())
}

async fn not_found(req: Request) -> ApiError {
    ApiError::NotFound { what: "route", id: req.uri().path().chars().take(200).collect() }
}

/// Bearer-token check (when a token is configured).
async fn auth(State(ctx): State<AppState>, req: Request, next: Next) -> Response {
    if let Some(token) = &ctx.config.auth_token {
        let ok = req
            .headers()
            .get(header::AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(bearer_token)
            .is_some_and(|t| constant_time_eq(t.as_bytes(), token.as_bytes()));
        if !ok {
            let mut r = ApiError::Unauthenticated.into_response();
            r.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            return r;
        }
    }
    next.run(req).await
}

/// The token of an `Authorization: Bearer <token>` value; the scheme name is case-insensitive
/// (RFC 7235 §2.1).
pub fn bearer_token(value: &str) -> Option<&str> {
    let (scheme, token) = value.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim_start_matches(' '))
}

/// Compare without early exit.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Request metrics and a span with the request id.
async fn observe(req: Request, next: Next) -> Response {
    let start = Instant::now();
    let method = req.method().to_string();
    let path = req.extensions().get::<MatchedPath>().map(|p| p.as_str().to_string()).unwrap_or_else(|| "unmatched".into());
    let rid = req.headers().get("x-request-id").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    let span = tracing::info_span!("http", method = %method, path = %path, request_id = %rid);
    let resp = {
        let _e = span.enter();
        tracing::debug!("request");
        drop(_e);
        use tracing::Instrument;
        next.run(req).instrument(span.clone()).await
    };
    let status = resp.status().as_u16().to_string();
    metrics::counter!("sdpgd_http_requests_total", "method" => method.clone(), "path" => path.clone(), "status" => status).increment(1);
    metrics::histogram!("sdpgd_http_request_duration_seconds", "method" => method, "path" => path).record(start.elapsed().as_secs_f64());
    resp
}

fn request_id(headers: &HeaderMap) -> Option<String> {
    headers.get("x-request-id").and_then(|v| v.to_str().ok()).map(str::to_string)
}

fn body_bytes(body: Result<Bytes, BytesRejection>, limit: usize) -> ApiResult<Bytes> {
    body.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::TooLarge { field: "body".into(), reason: format!("the request body is over the limit of {limit} bytes (SDPGD_MAX_BODY_BYTES)") }
        } else {
            ApiError::invalid("body", e.body_text())
        }
    })
}

fn json_body(body: Result<Bytes, BytesRejection>, limit: usize) -> ApiResult<Value> {
    let b = body_bytes(body, limit)?;
    if b.is_empty() {
        return Err(ApiError::invalid("body", "empty; a JSON object is required"));
    }
    parse_json_text(&b, "body")
}

fn query<T>(q: Result<Query<T>, QueryRejection>) -> ApiResult<T> {
    q.map(|Query(v)| v).map_err(|e| ApiError::invalid("query", e.body_text()))
}

#[utoipa::path(get, path = "/healthz", tag = "operations", responses((status = 200, description = "the process is up")))]
async fn healthz() -> Json<Value> {
    Json(json!({"status": "ok"}))
}

#[utoipa::path(get, path = "/readyz", tag = "operations",
    responses((status = 200, description = "the store is reachable"), (status = 503, body = ProblemDetails)))]
async fn readyz(State(ctx): State<AppState>) -> ApiResult<Json<Value>> {
    ctx.readiness.check(ctx.store.as_ref()).await?;
    if ctx.is_shutting_down() {
        return Err(ApiError::Unavailable("shutting down".into()));
    }
    Ok(Json(json!({"status": "ready"})))
}

#[utoipa::path(get, path = "/metrics", tag = "operations", responses((status = 200, description = "Prometheus text format", content_type = "text/plain")))]
async fn metrics_text(State(ctx): State<AppState>) -> Response {
    crate::telemetry::refresh_gauges(&ctx).await;
    (
        [(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; version=0.0.4"))],
        crate::telemetry::render(),
    )
        .into_response()
}

async fn openapi_json() -> Json<Value> {
    Json(openapi_value())
}

/// The same document as OpenAPI 3.0.3 (for clients that read only 3.0, such as OWSLib's `api()`).
async fn openapi_3_0_json() -> Json<Value> {
    Json(crate::openapi::to_openapi_3_0(openapi_value()))
}

/// The OpenAPI document of the REST API, as JSON.
pub fn openapi_value() -> Value {
    crate::openapi::complete(serde_json::to_value(ApiDoc::openapi()).unwrap_or(Value::Null))
}

#[utoipa::path(get, path = "/processes", tag = "processes", responses((status = 200, body = ProcessList)))]
async fn list_processes() -> Json<ProcessList> {
    Json(ops::list_processes())
}

#[utoipa::path(get, path = "/processes/{processId}", tag = "processes",
    params(("processId" = String, Path, description = "sdpgd, smoother or sonar-slam")),
    responses((status = 200, body = crate::ogc::ProcessDescription), (status = 404, body = ProblemDetails, description = "no-such-process")))]
async fn get_process(Path(id): Path<String>) -> ApiResult<Json<crate::ogc::ProcessDescription>> {
    Ok(Json(ops::get_process(&id)?))
}

#[utoipa::path(post, path = "/processes/{processId}/execution", tag = "jobs",
    params(("processId" = String, Path, description = "sdpgd, smoother or sonar-slam"),
           ("Idempotency-Key" = Option<String>, Header, pattern = "^[!-~]{1,200}$", description = "1 to 200 visible ASCII characters; same key + same body: the same job; different body: 409")),
    request_body(content = crate::schema::ExecuteBody, description = "the execute request: `inputs` (an inline problem, a run, or a survey's runs), optional `settings`, `compare`, `horizon`, `grid`, `baseline`, and the OGC members `response` and `outputs`"),
    responses((status = 201, body = JobView, description = "accepted; Location: /jobs/{jobId}"),
              (status = 200, body = JobView, description = "an idempotent retry: the existing job"),
              (status = 400, body = ProblemDetails), (status = 404, body = ProblemDetails), (status = 409, body = ProblemDetails),
              (status = 413, body = ProblemDetails), (status = 422, body = ProblemDetails),
              (status = 429, body = ProblemDetails, description = "queue full; see Retry-After")))]
async fn execute(State(ctx): State<AppState>, Path(id): Path<String>, headers: HeaderMap, body: Result<Bytes, BytesRejection>) -> ApiResult<Response> {
    let body = json_body(body, ctx.config.max_body_bytes)?;
    let key = match headers.get("idempotency-key") {
        None => None,
        Some(v) => Some(v.to_str().map_err(|_| ApiError::invalid("Idempotency-Key", "must be visible ASCII"))?.to_string()),
    };
    let sub = ops::submit_job(&ctx, SubmitRequest { process_id: id, body, idempotency_key: key, request_id: request_id(&headers) }).await?;
    let status = if sub.created { StatusCode::CREATED } else { StatusCode::OK };
    let loc = HeaderValue::from_str(&format!("/jobs/{}", sub.job.job_id)).map_err(|e| ApiError::Internal(e.to_string()))?;
    let mut resp = (status, [(header::LOCATION, loc)], Json(sub.job)).into_response();
    // Execution is always asynchronous: a `respond-async` preference is honoured (and said so),
    // `respond-sync` is not (RFC 7240 lets a server ignore a preference).
    if prefers_async(&headers) {
        resp.headers_mut().insert("preference-applied", HeaderValue::from_static("respond-async"));
    }
    Ok(resp)
}

/// Whether the `Prefer` header(s) ask for `respond-async` (RFC 7240: comma-separated, the
/// token case-insensitive).
fn prefers_async(headers: &HeaderMap) -> bool {
    headers
        .get_all("prefer")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|p| p.split(';').next().unwrap_or("").trim().eq_ignore_ascii_case("respond-async"))
}

#[utoipa::path(get, path = "/jobs", tag = "jobs", params(ListJobsQuery),
    responses((status = 200, body = JobList), (status = 400, body = ProblemDetails)))]
async fn list_jobs(State(ctx): State<AppState>, q: Result<Query<Vec<(String, String)>>, QueryRejection>) -> ApiResult<Json<JobList>> {
    Ok(Json(ops::list_jobs(&ctx, ListJobsQuery::from_pairs(query(q)?)?).await?))
}

#[utoipa::path(get, path = "/jobs/{jobId}", tag = "jobs", params(("jobId" = String, Path)),
    responses((status = 200, body = JobView), (status = 404, body = ProblemDetails)))]
async fn get_job(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<JobView>> {
    Ok(Json(ops::get_job(&ctx, &id).await?))
}

#[utoipa::path(post, path = "/jobs/{jobId}/cancel", tag = "jobs", params(("jobId" = String, Path)),
    responses((status = 200, body = JobView, description = "the job's state (cancelling a finished job is not an error)"), (status = 404, body = ProblemDetails)))]
async fn cancel_job(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<JobView>> {
    Ok(Json(ops::cancel_job(&ctx, &id).await?))
}

#[utoipa::path(delete, path = "/jobs/{jobId}", tag = "jobs", params(("jobId" = String, Path)),
    responses((status = 200, body = JobView, description = "dismissed and removed"), (status = 404, body = ProblemDetails)))]
async fn delete_job(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<JobView>> {
    Ok(Json(ops::delete_job(&ctx, &id).await?))
}

#[utoipa::path(get, path = "/jobs/{jobId}/results", tag = "jobs", params(("jobId" = String, Path)),
    responses((status = 200, body = Object, description = "estimator::format::solution_to_json plus method, structure, compare"),
              (status = 404, body = ProblemDetails, description = "unknown job, or results not ready")))]
async fn get_results(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<Value>> {
    Ok(Json(ops::get_results(&ctx, &id).await?))
}

#[utoipa::path(get, path = "/jobs/{jobId}/results/{outputId}", tag = "jobs",
    params(("jobId" = String, Path), ("outputId" = String, Path, description = "an output id of the job's process (its description's `outputs`)")),
    responses((status = 200, body = Object, description = "the output's value (JSON)"),
              (status = 404, body = ProblemDetails, description = "no-such-job, result-not-ready, or an output the process does not have or the job did not make")))]
async fn get_result_output(State(ctx): State<AppState>, Path((id, output)): Path<(String, String)>) -> ApiResult<Json<Value>> {
    Ok(Json(ops::get_result_output(&ctx, &id, &output).await?))
}

#[utoipa::path(get, path = "/jobs/{jobId}/results/grid.png", tag = "jobs", params(("jobId" = String, Path)),
    responses((status = 200, description = "the seabed grid as an RGBA PNG of nx × ny pixels (row 0 = largest y; colour-mapped seabed z, NED down; empty cells transparent)", content_type = "image/png"),
              (status = 404, body = ProblemDetails, description = "unknown job, results not ready, or the job made no grid")))]
async fn get_grid_png(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    let png = ops::get_grid_png(&ctx, &id).await?;
    Ok(([(header::CONTENT_TYPE, HeaderValue::from_static("image/png"))], png).into_response())
}

async fn grid_export(ctx: &Ctx, id: &str, format: crate::export::Format) -> ApiResult<Response> {
    let bytes = ops::get_grid_export(ctx, id, format).await?;
    let disposition = format!("attachment; filename=\"{id}-{}\"", format.file_name());
    let mut r = ([(header::CONTENT_TYPE, HeaderValue::from_static(format.content_type()))], bytes).into_response();
    if let Ok(v) = HeaderValue::from_str(&disposition) {
        r.headers_mut().insert(header::CONTENT_DISPOSITION, v);
    }
    Ok(r)
}

#[utoipa::path(get, path = "/jobs/{jobId}/results/grid.tif", tag = "jobs", params(("jobId" = String, Path)),
    responses((status = 200, description = "the seabed grid as a GeoTIFF: float32 bands elevation (m, positive up = −seabed_z), uncertainty (m), count; nodata −99999; UTM (EPSG 326zz/327zz) when the run has an `origin`, else a local engineering CRS in metres at the NED origin (server/README.md, \"Grid exports\")", content_type = "image/tiff"),
              (status = 404, body = ProblemDetails, description = "unknown job, results not ready, or the job made no grid"),
              (status = 422, body = ProblemDetails, description = "the grid cannot be placed (origin outside the UTM latitudes, a non-NED run)")))]
async fn get_grid_tif(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    grid_export(&ctx, &id, crate::export::Format::GeoTiff).await
}

#[utoipa::path(get, path = "/jobs/{jobId}/results/grid.asc", tag = "jobs", params(("jobId" = String, Path)),
    responses((status = 200, description = "the elevation (m, positive up) as an ESRI ASCII grid in the local CRS (metres east/north of the NED origin), nodata −99999", content_type = "text/plain"),
              (status = 404, body = ProblemDetails, description = "unknown job, results not ready, or the job made no grid"),
              (status = 422, body = ProblemDetails, description = "the grid cannot be placed")))]
async fn get_grid_asc(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    grid_export(&ctx, &id, crate::export::Format::Asc).await
}

#[utoipa::path(get, path = "/jobs/{jobId}/results/grid.xyz", tag = "jobs", params(("jobId" = String, Path)),
    responses((status = 200, description = "one filled cell per line: `easting northing elevation` (cell centres, the GeoTIFF's CRS, elevation positive up)", content_type = "text/plain"),
              (status = 404, body = ProblemDetails, description = "unknown job, results not ready, or the job made no grid"),
              (status = 422, body = ProblemDetails, description = "the grid cannot be placed")))]
async fn get_grid_xyz(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Response> {
    grid_export(&ctx, &id, crate::export::Format::Xyz).await
}

/// `grid/tiles/{col}/{row}` query.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TileQuery {
    /// Cells a side (default 512).
    size: Option<String>,
    /// `json` (default), `tif`, `asc` or `xyz`.
    format: Option<String>,
}

/// A tile index or size from the path or query, naming the field.
fn tile_number(v: &str, field: &str) -> ApiResult<u32> {
    v.trim().parse::<u32>().map_err(|_| ApiError::invalid(field, format!("must be a non-negative integer, got `{}`", v.chars().take(40).collect::<String>())))
}

#[utoipa::path(get, path = "/jobs/{jobId}/results/grid/tiles/{col}/{row}", tag = "jobs",
    params(("jobId" = String, Path), ("col" = u32, Path, description = "tile column, along x (north) from the grid's x_min"), ("row" = u32, Path, description = "tile row, along y (east) from y_min"),
           ("size" = Option<u32>, Query, description = "cells a side, 1 to 2000 (default 512)"), ("format" = Option<String>, Query, description = "json (default: the grid document of the tile), tif, asc or xyz (the tile as that export)")),
    responses((status = 200, description = "the tile: a grid document (the job's grid members over the tile's cells, x_min/y_min of the tile, `tile`: {col, row, size, cols, rows}) or the tile's export file; a survey-grid job's tiles are made from its merged per-run sums, so grids larger than one document are read this way"),
              (status = 400, body = ProblemDetails, description = "bad col, row, size or format (named)"),
              (status = 404, body = ProblemDetails, description = "unknown job, results not ready, or the job made no grid")))]
async fn get_grid_tile(
    State(ctx): State<AppState>,
    Path((id, col, row)): Path<(String, String, String)>,
    q: Result<Query<TileQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let q = query(q)?;
    let t = crate::survey::TileRequest { col: tile_number(&col, "col")?, row: tile_number(&row, "row")?, size: q.size.as_deref().map(|s| tile_number(s, "size")).transpose()? };
    let format = match q.format.as_deref() {
        None | Some("json") => None,
        Some(f) => Some(crate::export::Format::parse(f).ok_or_else(|| ApiError::invalid("format", format!("`{f}`: expected json, tif, asc or xyz")))?),
    };
    let bytes = ops::get_grid_tile(&ctx, &id, t, format).await?;
    let ct = format.map_or("application/json", |f| f.content_type());
    Ok(([(header::CONTENT_TYPE, HeaderValue::from_static(ct))], bytes).into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EventsQuery {
    /// Resume after this sequence number (alternative to the Last-Event-ID header); parsed
    /// here so that a bad value is reported as `after`.
    after: Option<String>,
}

/// A resume point: an event sequence number, 0 to [`ops::MAX_SEQUENCE`].
fn sequence_param(v: &str, field: &str) -> ApiResult<u64> {
    v.trim().parse::<u64>().map_err(|_| {
        ApiError::invalid(field, format!("must be an event sequence number (0 to {}), got `{}`", ops::MAX_SEQUENCE, v.chars().take(40).collect::<String>()))
    })
}

#[utoipa::path(get, path = "/jobs/{jobId}/events", tag = "jobs",
    params(("jobId" = String, Path), ("Last-Event-ID" = Option<u64>, Header, description = "resume after this event (the last one received); wins over `after`"),
           ("after" = Option<u64>, Query, maximum = 9223372036854775807_u64, description = "resume after this event (0 = from the start)")),
    responses((status = 200, description = "Server-Sent Events: status, progress, row_result, profile, grid, completed; id = sequence. Ends after the terminal status event (a deleted job: a `dismissed` status event).", content_type = "text/event-stream"),
              (status = 204, description = "the job had ended at or before the resume point: no event remains (an EventSource stops reconnecting); `x-job-status` is its terminal status"),
              (status = 400, body = ProblemDetails, content_type = "application/problem+json", description = "`after` / `Last-Event-ID` not a sequence number, or past the job's last event"),
              (status = 404, body = ProblemDetails, content_type = "application/problem+json")))]
async fn job_events(
    State(ctx): State<AppState>,
    Path(id): Path<String>,
    headers: HeaderMap,
    q: Result<Query<EventsQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let q = query(q)?;
    let (after, field) = match headers.get("last-event-id") {
        Some(v) => (sequence_param(v.to_str().unwrap_or("?"), "Last-Event-ID")?, "Last-Event-ID"),
        None => match q.after.as_deref() {
            Some(a) => (sequence_param(a, "after")?, "after"),
            None => (0, "after"),
        },
    };
    match ops::watch_job(&ctx, &id, after, field).await? {
        ops::Watch::Ended(status) => Ok((StatusCode::NO_CONTENT, [("x-job-status", HeaderValue::from_static(status.as_str()))]).into_response()),
        ops::Watch::Events(rx) => {
            let stream = futures::StreamExt::map(tokio_stream::wrappers::ReceiverStream::new(rx), |w| Ok::<_, Infallible>(sse_event(w)));
            Ok(Sse::new(stream).keep_alive(KeepAlive::default()).into_response())
        }
    }
}

/// How long an `EventSource` should wait before it reconnects after an interrupted watch.
const SSE_RETRY_AFTER_INTERRUPTION: std::time::Duration = std::time::Duration::from_secs(3);

/// One watch item as an SSE event: a job event with its sequence as `id:`; an interruption as
/// an `interrupted` event without `id:` (so `Last-Event-ID` stays the last job event) and a
/// `retry:` hint, after which the stream ends and the client resumes.
fn sse_event(w: ops::Watched) -> Event {
    match w {
        ops::Watched::Event(ev) => Event::default().id(ev.sequence.to_string()).event(ev.kind.clone()).data(sse_data(&ev)),
        ops::Watched::Interrupted { reason } => Event::default()
            .event("interrupted")
            .retry(SSE_RETRY_AFTER_INTERRUPTION)
            .data(json!({"reason": reason, "retry_after_ms": SSE_RETRY_AFTER_INTERRUPTION.as_millis() as u64}).to_string()),
    }
}

/// The SSE `data:` of an event: its data as one line of JSON (`id:` is the sequence, `event:` the type).
pub fn sse_data(ev: &JobEvent) -> String {
    ev.data.to_string()
}

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
struct CreateRunQuery {
    /// Create the run open (batches follow).
    open: Option<bool>,
}

#[utoipa::path(post, path = "/runs", tag = "runs", params(CreateRunQuery),
    request_body(content = Run, description = "the run: its name, frame and recorded streams (each `columns`, `t`, `values`)"),
    responses((status = 201, body = RunSummary), (status = 400, body = ProblemDetails), (status = 413, body = ProblemDetails)))]
async fn create_run(State(ctx): State<AppState>, q: Result<Query<CreateRunQuery>, QueryRejection>, body: Result<Bytes, BytesRejection>) -> ApiResult<Response> {
    let q = query(q)?;
    let v = json_body(body, ctx.config.max_body_bytes)?;
    let run: Run = decode_json(v, "")?;
    let s = ops::create_run(&ctx, run, q.open.unwrap_or(false)).await?;
    let loc = HeaderValue::from_str(&format!("/runs/{}", s.id)).map_err(|e| ApiError::Internal(e.to_string()))?;
    Ok((StatusCode::CREATED, [(header::LOCATION, loc)], Json(s)).into_response())
}

#[utoipa::path(post, path = "/runs/{runId}/batches", tag = "runs", params(("runId" = String, Path)),
    request_body(content = RunBatch, description = "samples appended to an open run: the same streams (same columns), later times"),
    responses((status = 200, body = RunSummary), (status = 400, body = ProblemDetails), (status = 404, body = ProblemDetails),
              (status = 409, body = ProblemDetails, description = "the run is closed"), (status = 413, body = ProblemDetails)))]
async fn append_batch(State(ctx): State<AppState>, Path(id): Path<String>, body: Result<Bytes, BytesRejection>) -> ApiResult<Json<RunSummary>> {
    let v = json_body(body, ctx.config.max_body_bytes)?;
    let batch: RunBatch = decode_json(v, "")?;
    Ok(Json(ops::append_run_batch(&ctx, &id, batch).await?))
}

#[utoipa::path(post, path = "/runs/{runId}/close", tag = "runs", params(("runId" = String, Path)),
    responses((status = 200, body = RunSummary), (status = 404, body = ProblemDetails)))]
async fn close_run(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<RunSummary>> {
    Ok(Json(ops::close_run(&ctx, &id).await?))
}

#[utoipa::path(put, path = "/runs/{runId}/model", tag = "runs", params(("runId" = String, Path)),
    request_body = RunModelRequest,
    responses((status = 200, body = RunModelView, description = "stored; with the identification report when identified"),
              (status = 400, body = ProblemDetails), (status = 404, body = ProblemDetails)))]
async fn set_run_model(State(ctx): State<AppState>, Path(id): Path<String>, body: Result<Bytes, BytesRejection>) -> ApiResult<Json<RunModelView>> {
    let v = json_body(body, ctx.config.max_body_bytes)?;
    let req = RunModelRequest::try_from(v)?;
    Ok(Json(ops::set_run_model(&ctx, &id, req).await?))
}

#[utoipa::path(get, path = "/runs/{runId}/model", tag = "runs", params(("runId" = String, Path)),
    responses((status = 200, body = RunModelView), (status = 404, body = ProblemDetails, description = "no such run, or it has no model")))]
async fn get_run_model(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<RunModelView>> {
    Ok(Json(ops::get_run_model(&ctx, &id).await?))
}

#[utoipa::path(delete, path = "/runs/{runId}/model", tag = "runs", params(("runId" = String, Path)),
    responses((status = 200, body = RunSummary, description = "removed (also when there was none)"), (status = 404, body = ProblemDetails)))]
async fn delete_run_model(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<RunSummary>> {
    Ok(Json(ops::delete_run_model(&ctx, &id).await?))
}

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
struct PageQuery {
    /// Page size, 1–1000 (default 50).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<usize>,
    /// Cursor from the previous page.
    cursor: Option<String>,
}

#[utoipa::path(get, path = "/runs", tag = "runs", params(PageQuery), responses((status = 200, body = RunList)))]
async fn list_runs(State(ctx): State<AppState>, q: Result<Query<PageQuery>, QueryRejection>) -> ApiResult<Json<RunList>> {
    let q = query(q)?;
    Ok(Json(ops::list_runs(&ctx, q.limit, q.cursor).await?))
}

#[utoipa::path(get, path = "/runs/{runId}", tag = "runs", params(("runId" = String, Path)),
    responses((status = 200, body = RunSummary), (status = 404, body = ProblemDetails)))]
async fn get_run(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<RunSummary>> {
    Ok(Json(ops::get_run(&ctx, &id).await?))
}

#[utoipa::path(get, path = "/runs/{runId}/data", tag = "runs", params(("runId" = String, Path)),
    responses((status = 200, body = Run, description = "the full Run"), (status = 404, body = ProblemDetails)))]
async fn get_run_data(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<Json<Run>> {
    Ok(Json(ops::get_run_data(&ctx, &id).await?.1))
}

#[utoipa::path(delete, path = "/runs/{runId}", tag = "runs", params(("runId" = String, Path)),
    responses((status = 204, description = "deleted"), (status = 404, body = ProblemDetails)))]
async fn delete_run(State(ctx): State<AppState>, Path(id): Path<String>) -> ApiResult<StatusCode> {
    ops::delete_run(&ctx, &id).await?;
    Ok(StatusCode::NO_CONTENT)
}

#[utoipa::path(post, path = "/runs/import", tag = "runs",
    params(("name" = Option<String>, Query, description = "name of the new run"),
           ("format" = Option<String>, Query, description = "rosbag or mcap (default: detected)")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "the recording; query parameters are the importer's options: `profile` (a built-in vehicle profile's name or a profile document, TOML or JSON, see docs/vehicle-profiles.md; applied first), topic roles such as dvl=/rov/dvl, optional=current, frame, time, …"),
    responses((status = 201, body = RunSummary), (status = 400, body = ProblemDetails), (status = 413, body = ProblemDetails), (status = 422, body = ProblemDetails)))]
async fn import_run(State(ctx): State<AppState>, q: Result<Query<Vec<(String, String)>>, QueryRejection>, body: Result<Bytes, BytesRejection>) -> ApiResult<Response> {
    let q = query(q)?;
    let bytes = body_bytes(body, ctx.config.max_body_bytes)?;
    let s = ops::import_run(&ctx, bytes.to_vec(), q).await?;
    let loc = HeaderValue::from_str(&format!("/runs/{}", s.id)).map_err(|e| ApiError::Internal(e.to_string()))?;
    Ok((StatusCode::CREATED, [(header::LOCATION, loc)], Json(s)).into_response())
}

/// The OpenAPI document (generated from the handlers' annotations).
#[derive(OpenApi)]
#[openapi(
    info(title = "sdpgd", description = "SDP-GD estimation of time-varying output maps as a service (OGC API – Processes style jobs, runs)."),
    paths(root, conformance, healthz, readyz, metrics_text, list_processes, get_process, execute, list_jobs, get_job, cancel_job, delete_job, get_results,
          get_result_output, get_grid_png, get_grid_tif, get_grid_asc, get_grid_xyz, get_grid_tile, job_events, create_run, append_batch, close_run, list_runs, get_run, get_run_data, delete_run, import_run,
          set_run_model, get_run_model, delete_run_model),
    components(schemas(ProblemDetails, JobView, JobStatus, JobErrorInfo, Link, JobEvent, RunSummary, RunState, JobList, RunList, ProcessList, ProcessSummary,
                       RunModelRequest, RunModelView, crate::ogc::LandingPage, crate::ogc::Conformance, crate::ogc::ProcessDescription,
                       crate::exec::GridRequest, crate::profile::SoundingSet, crate::schema::ExecuteBody, Run, RunBatch))
)]
pub struct ApiDoc;
