//! The transport-free core: one function per operation. REST and gRPC handlers only decode,
//! authorise and encode around these.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};
use serde_json::Value;
use tokio::sync::{Notify, broadcast, mpsc, watch};
use utoipa::ToSchema;

use crate::config::Config;
use crate::error::{ApiError, decode_json};
use crate::events::EventHub;
use crate::exec::{self, JobInputs};
use crate::model::*;
use crate::runs::{Run, RunBatch, Stream};
use crate::store::{AppendOutcome, CancelOutcome, InsertOutcome, JobFilter, JobStore, ModelOutcome};

/// The core operations and the gRPC rpc that exposes each (checked against the proto by a test).
pub const CORE_OPERATIONS: &[(&str, &str)] = &[
    ("list_processes", "ListProcesses"),
    ("submit_job", "Execute"),
    ("get_job", "GetJob"),
    ("list_jobs", "ListJobs"),
    ("cancel_job", "CancelJob"),
    ("delete_job", "DeleteJob"),
    ("get_results", "GetResults"),
    ("get_grid_png", "GetGridImage"),
    ("get_grid_export", "GetGridExport"),
    ("get_grid_tile", "GetGridTile"),
    ("watch_job", "WatchJob"),
    ("create_run", "CreateRun"),
    ("upload_run", "UploadRun"),
    ("get_run_data", "GetRun"),
    ("list_runs", "ListRuns"),
    ("delete_run", "DeleteRun"),
    ("import_run", "ImportRun"),
    ("set_run_model", "SetRunModel"),
    ("get_run_model", "GetRunModel"),
    ("delete_run_model", "DeleteRunModel"),
];

/// Everything an operation needs: configuration, store, live events, the worker wake-up and
/// the cancellation tokens of the jobs running in this process.
pub struct Ctx {
    pub config: Config,
    pub store: Arc<dyn JobStore>,
    pub hub: EventHub,
    /// Wakes a worker when a job is queued: here by `submit_job`, and, on a shared store, by
    /// the relay when another replica queues or re-queues one (`JobStore::relay_events`).
    pub queued: Arc<Notify>,
    /// Cancellation tokens of the jobs running here.
    pub running: Mutex<HashMap<String, estimator::CancelToken>>,
    /// The leases this process's workers hold, job id → lease owner, from the claim until the
    /// job's outcome is stored or given up (solving and finishing alike). The maintenance loop
    /// renews them before it recovers expired leases (`worker::renew_held_leases`), so it never
    /// re-queues a job that a worker here is still trying to finish after an outage.
    pub leases: Mutex<HashMap<String, String>>,
    /// Identity of this process (prefix of worker lease owners).
    pub instance_id: String,
    /// Set when shutting down: workers stop claiming, interrupted jobs are re-queued.
    pub shutting_down: AtomicBool,
    /// Becomes true at shutdown (ends event streams).
    pub shutdown: watch::Receiver<bool>,
    /// The store's readiness probe, shared by `/readyz` and gRPC health.
    pub readiness: crate::readiness::Readiness,
}

impl Ctx {
    /// Whether the process is shutting down.
    pub fn is_shutting_down(&self) -> bool {
        self.shutting_down.load(Ordering::SeqCst)
    }
}

/// One process description (OGC process summary).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProcessSummary {
    pub id: String,
    pub title: String,
    pub description: String,
    pub version: String,
    #[serde(rename = "jobControlOptions")]
    pub job_control_options: Vec<String>,
    pub links: Vec<Link>,
}

/// The process list.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProcessList {
    pub processes: Vec<ProcessSummary>,
    pub links: Vec<Link>,
}

fn process(id: &str) -> ProcessSummary {
    let (title, description) = match id {
        "survey-grid" => (
            "Survey grid over many runs",
            "One seabed grid over a survey's runs (`inputs.runs`): each run reconstructed by sdpgd as a run job with `grid` would be, every run's soundings gridded together (Gaussian-weighted elevation, uncertainty, spread, hits). The result keeps each run's mergeable per-cell sums (`parts`): a job with `inputs.base` (an earlier survey-grid job) adds runs without redoing the base's. Large grids in tiles: GET /jobs/{jobId}/results/grid/tiles/{col}/{row}.",
        ),
        "sdpgd" => (
            "SDP-GD output-map estimation",
            "MAP estimation of the time-varying output maps C_k (SDP warm start with Clarabel PSD cones, quasi-Newton refinement) of an inline problem or a run.",
        ),
        "smoother" => ("Dual Kalman smoother", "The closed-form dual Kalman (RTS) smoother for θ with the output covariance held fixed."),
        "smoothing-spline" => (
            "Smoothing spline of each row",
            "The classical reference: each measurement row smoothed on its own by the cubic smoothing spline at the samples' times (Kalman filter and RTS smoother of the integrated-Wiener prior, O(n)), λ chosen by the diffuse marginal likelihood (generalised ML / REML, no truth used). Results: `predicted`, `predicted_std`, and per row λ, σ and the log likelihood in `rows`.",
        ),
        "sonar-slam-prefiltered" => (
            "Sonar-based SLAM baseline with a pre-filtered map",
            "As sonar-slam, with the map run's ranges low-passed first (4th-order Butterworth, zero phase; the thesis' 'SLAM + filter'). Settings in `baseline`; needs runs or an inline problem with `navigation`.",
        ),
        _ => (
            "Sonar-based SLAM baseline",
            "Dead reckoning, a Kalman filter on position and velocity, and a nearest-neighbour range lookup in a map run. Settings in `baseline`; needs runs (inputs.run, inputs.map_run) or an inline problem with `navigation`.",
        ),
    };
    ProcessSummary {
        id: id.into(),
        title: title.into(),
        description: description.into(),
        version: env!("CARGO_PKG_VERSION").into(),
        job_control_options: vec!["async-execute".into(), "dismiss".into()],
        links: vec![
            Link::new("self", format!("/processes/{id}"), Some("application/json")),
            Link::new("http://www.opengis.net/def/rel/ogc/1.0/execute", format!("/processes/{id}/execution"), Some("application/json")),
        ],
    }
}

/// The processes this service runs.
pub fn list_processes() -> ProcessList {
    ProcessList { processes: PROCESSES.iter().map(|p| process(p)).collect(), links: vec![Link::new("self", "/processes", Some("application/json"))] }
}

/// The seabed grid of a successful job as a PNG image (REST `grid.png`, gRPC `GetGridImage`).
pub async fn get_grid_png(ctx: &Ctx, id: &str) -> Result<Vec<u8>, ApiError> {
    let (_, doc) = get_result_document(ctx, id).await?;
    let grid = match doc.get("grid") {
        Some(g) if g.is_object() => g,
        _ => return Err(ApiError::NotFound { what: "grid of job", id: id.to_string() }),
    };
    crate::profile::grid_png(grid).map_err(|e| ApiError::Internal(format!("grid image: {e}")))
}

/// The seabed grid of a successful job as a file for GIS (REST `grid.tif` / `grid.asc` /
/// `grid.xyz`, gRPC `GetGridExport`; formats and conventions in [`crate::export`]).
pub async fn get_grid_export(ctx: &Ctx, id: &str, format: crate::export::Format) -> Result<Vec<u8>, ApiError> {
    let (_, doc) = get_result_document(ctx, id).await?;
    let grid = match doc.get("grid") {
        Some(g) if g.is_object() => g,
        _ => return Err(ApiError::NotFound { what: "grid of job", id: id.to_string() }),
    };
    crate::export::export(grid, format).map_err(|e| ApiError::unprocessable(e.field, e.reason))
}

/// Tile (col, row) of a successful job's grid, `size` cells a side (REST
/// `grid/tiles/{col}/{row}`, gRPC `GetGridTile`): as a grid document (`format` None) or as a
/// file of that format (the tile's own GeoTIFF / ASC / XYZ). A survey grid larger than one
/// document is read this way ([`crate::survey::tile`]).
pub async fn get_grid_tile(ctx: &Ctx, id: &str, t: crate::survey::TileRequest, format: Option<crate::export::Format>) -> Result<Vec<u8>, ApiError> {
    let (_, doc) = get_result_document(ctx, id).await?;
    let id = id.to_string();
    let tile = tokio::task::spawn_blocking(move || crate::survey::tile(&id, &doc, t)).await.map_err(|e| ApiError::Internal(format!("tile task: {e}")))??;
    match format {
        None => serde_json::to_vec(&tile).map_err(|e| ApiError::Internal(e.to_string())),
        Some(f) => crate::export::export(&tile, f).map_err(|e| ApiError::unprocessable(e.field, e.reason)),
    }
}

/// One process's description: its summary with inputs and outputs (OGC process description).
pub fn get_process(id: &str) -> Result<crate::ogc::ProcessDescription, ApiError> {
    exec::check_process(id)?;
    Ok(crate::ogc::describe(process(id)))
}

/// A job submission as the transports hand it over.
#[derive(Clone, Debug)]
pub struct SubmitRequest {
    pub process_id: String,
    pub body: Value,
    pub idempotency_key: Option<String>,
    pub request_id: Option<String>,
}

/// What a submission did.
#[derive(Clone, Debug)]
pub struct Submitted {
    pub job: JobView,
    /// False when an idempotent retry returned the existing job.
    pub created: bool,
}

/// Validate and queue a job. The job is committed to the store before this returns; a worker
/// is then woken.
pub async fn submit_job(ctx: &Ctx, req: SubmitRequest) -> Result<Submitted, ApiError> {
    if let Some(k) = &req.idempotency_key {
        if k.is_empty() || k.len() > 200 || !k.chars().all(|c| c.is_ascii_graphic()) {
            return Err(ApiError::invalid("Idempotency-Key", "must be 1 to 200 visible ASCII characters"));
        }
    }
    let parsed = exec::decode_execute(&req.process_id, &req.body)?;
    crate::ogc::execute_members(&req.process_id, &req.body)?;
    match &parsed.inputs {
        JobInputs::Inline { problem } => {
            let problem = problem.clone();
            tokio::task::spawn_blocking(move || exec::check_inline_problem(&problem))
                .await
                .map_err(|e| ApiError::Internal(format!("validation task: {e}")))??;
        }
        JobInputs::Survey(s) => crate::survey::check_submission(ctx, s, &parsed).await?,
        JobInputs::Run { run, map_run, .. } => {
            for (field, id) in [("inputs.run", Some(run)), ("inputs.map_run", map_run.as_ref())] {
                if let Some(id) = id {
                    match ctx.store.get_run(id).await? {
                        None => return Err(ApiError::UnknownReference { field: field.into(), what: "run", id: id.clone() }),
                        Some(s) if s.status == RunState::Open => {
                            return Err(ApiError::unprocessable(field, format!("run `{id}` is still open; close it first")));
                        }
                        _ => {}
                    }
                }
            }
        }
    }
    let new = NewJob {
        id: uuid::Uuid::now_v7().to_string(),
        process_id: req.process_id.clone(),
        request_hash: exec::request_hash(&req.process_id, &req.body),
        request: req.body,
        idempotency_key: req.idempotency_key.clone(),
        runs: parsed.run_ids(),
        created_ms: now_ms(),
        request_id: req.request_id,
    };
    match ctx.store.insert_job(new, ctx.config.max_queued).await? {
        InsertOutcome::Inserted(job, ev) => {
            ctx.hub.publish(&job.id, ev);
            ctx.queued.notify_one();
            metrics::counter!("sdpgd_jobs_submitted_total", "process" => job.process_id.clone()).increment(1);
            tracing::info!(job_id = %job.id, process = %job.process_id, request_id = job.request_id.as_deref().unwrap_or(""), "job accepted");
            Ok(Submitted { job: JobView::from(&job), created: true })
        }
        InsertOutcome::Existing(job) => Ok(Submitted { job: JobView::from(&job), created: false }),
        InsertOutcome::Conflict(job) => Err(ApiError::IdempotencyConflict { key: req.idempotency_key.unwrap_or_default(), job_id: job.id }),
        InsertOutcome::QueueFull => {
            metrics::counter!("sdpgd_jobs_rejected_total", "reason" => "queue_full").increment(1);
            Err(ApiError::QueueFull { max_queued: ctx.config.max_queued, retry_after_s: ctx.config.retry_after_s })
        }
    }
}

fn check_id(id: &str, what: &'static str) -> Result<(), ApiError> {
    if id.is_empty() || id.len() > 64 || !id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        return Err(ApiError::NotFound { what, id: id.chars().take(64).collect() });
    }
    Ok(())
}

/// One job's status.
pub async fn get_job(ctx: &Ctx, id: &str) -> Result<JobView, ApiError> {
    check_id(id, "job")?;
    ctx.store.get_job(id).await?.map(|j| JobView::from(&j)).ok_or_else(|| ApiError::job_not_found(id))
}

/// Job listing query (all optional; the OGC job-list parameters and ours).
#[derive(Clone, Debug, Default, PartialEq, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct ListJobsQuery {
    /// `accepted`, `running`, `successful`, `failed` or `dismissed`; repeat for any of several.
    #[serde(default)]
    pub status: Vec<String>,
    /// OGC job type; every job here is `process` (repeatable).
    #[serde(default, rename = "type")]
    #[param(rename = "type")]
    pub types: Vec<String>,
    #[serde(rename = "processID")]
    #[param(rename = "processID")]
    pub process_id: Option<String>,
    /// A run id.
    pub run: Option<String>,
    /// OGC: an RFC 3339 instant or interval `start/end` (`..` = open) the job's creation time
    /// is in.
    pub datetime: Option<String>,
    /// RFC 3339.
    #[serde(rename = "createdAfter")]
    #[param(rename = "createdAfter")]
    pub created_after: Option<String>,
    /// RFC 3339.
    #[serde(rename = "createdBefore")]
    #[param(rename = "createdBefore")]
    pub created_before: Option<String>,
    /// Page size, 1–1000 (default 50).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<usize>,
    /// Cursor from the previous page's `next` link.
    pub cursor: Option<String>,
}

impl ListJobsQuery {
    /// From a query string's pairs, in order (`status` and `type` may repeat); a bad or
    /// unknown parameter is named. `f=json` (OGC format selection) is accepted.
    pub fn from_pairs(pairs: Vec<(String, String)>) -> Result<Self, ApiError> {
        let mut q = ListJobsQuery::default();
        for (k, v) in pairs {
            let once = |slot: &mut Option<String>, v: String| -> Result<(), ApiError> {
                if slot.is_some() {
                    return Err(ApiError::invalid(k.clone(), "given twice"));
                }
                *slot = Some(v);
                Ok(())
            };
            match k.as_str() {
                "status" => q.status.push(v),
                "type" => q.types.push(v),
                "processID" => once(&mut q.process_id, v)?,
                "run" => once(&mut q.run, v)?,
                "datetime" => once(&mut q.datetime, v)?,
                "createdAfter" => once(&mut q.created_after, v)?,
                "createdBefore" => once(&mut q.created_before, v)?,
                "cursor" => once(&mut q.cursor, v)?,
                "limit" => {
                    if q.limit.is_some() {
                        return Err(ApiError::invalid("limit", "given twice"));
                    }
                    q.limit = Some(v.trim().parse::<usize>().map_err(|_| ApiError::invalid("limit", "must be an integer between 1 and 1000"))?);
                }
                "f" if v == "json" => {}
                "f" => return Err(ApiError::invalid("f", "only `json` is served here")),
                other => {
                    return Err(ApiError::invalid(
                        other.chars().take(64).collect::<String>(),
                        "unknown parameter; expected status, type, processID, run, datetime, createdAfter, createdBefore, limit, cursor",
                    ));
                }
            }
        }
        Ok(q)
    }
}

/// A page of jobs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobList {
    pub jobs: Vec<JobView>,
    /// Cursor of the next page (also in the `next` link).
    pub next_cursor: Option<String>,
    pub links: Vec<Link>,
}

fn limit_of(limit: Option<usize>) -> Result<usize, ApiError> {
    match limit {
        None => Ok(50),
        Some(l) if (1..=1000).contains(&l) => Ok(l),
        Some(_) => Err(ApiError::invalid("limit", "must be between 1 and 1000")),
    }
}

/// Jobs, newest first. Several `status` values: one keyset page per status, merged (the
/// cursor is the last job shown, so the pages stay exact).
pub async fn list_jobs(ctx: &Ctx, q: ListJobsQuery) -> Result<JobList, ApiError> {
    let mut statuses: Vec<JobStatus> = Vec::new();
    for s in q.status.iter().filter(|s| !s.is_empty()) {
        let st = s.parse::<JobStatus>().map_err(|e| ApiError::invalid("status", e))?;
        if !statuses.contains(&st) {
            statuses.push(st);
        }
    }
    if let Some(p) = q.process_id.as_deref().filter(|p| !p.is_empty()) {
        if !PROCESSES.contains(&p) {
            return Err(ApiError::invalid("processID", format!("unknown process `{p}`")));
        }
    }
    let time = |v: &Option<String>, f: &str| -> Result<Option<i64>, ApiError> {
        match v.as_deref() {
            None | Some("") => Ok(None),
            Some(s) => parse_rfc3339(s).map(Some).ok_or_else(|| ApiError::invalid(f, "must be an RFC 3339 time, e.g. 2026-01-31T12:00:00Z")),
        }
    };
    let mut created_after_ms = time(&q.created_after, "createdAfter")?;
    let mut created_before_ms = time(&q.created_before, "createdBefore")?;
    if let Some(d) = q.datetime.as_deref().filter(|d| !d.is_empty()) {
        let (a, b) = crate::ogc::datetime_bounds(d)?;
        created_after_ms = created_after_ms.max(a);
        created_before_ms = match (created_before_ms, b) {
            (Some(x), Some(y)) => Some(x.min(y)),
            (x, y) => x.or(y),
        };
    }
    let cursor = q.cursor.clone().filter(|c| !c.is_empty());
    if let Some(c) = &cursor {
        crate::store::decode_cursor(c).ok_or_else(|| ApiError::invalid("cursor", "not a cursor returned by this service"))?;
    }
    let limit = limit_of(q.limit)?;
    let filter = JobFilter {
        status: None,
        process_id: q.process_id.clone().filter(|p| !p.is_empty()),
        run: q.run.clone().filter(|r| !r.is_empty()),
        created_after_ms,
        created_before_ms,
        limit,
        cursor,
    };
    let (items, next_cursor) = if !crate::ogc::type_matches(&q.types) {
        (Vec::new(), None)
    } else if statuses.len() <= 1 {
        let page = ctx.store.list_jobs(&JobFilter { status: statuses.first().copied(), ..filter.clone() }).await?;
        (page.items, page.next_cursor)
    } else {
        let mut all = Vec::new();
        let mut more = false;
        for st in &statuses {
            let page = ctx.store.list_jobs(&JobFilter { status: Some(*st), ..filter.clone() }).await?;
            more |= page.next_cursor.is_some();
            all.extend(page.items);
        }
        all.sort_by(|a, b| (b.created_ms, &b.id).cmp(&(a.created_ms, &a.id)));
        more |= all.len() > limit;
        all.truncate(limit);
        let next = if more { all.last().map(|j| crate::store::encode_cursor(j.created_ms, &j.id)) } else { None };
        (all, next)
    };
    let mut links = vec![Link::new("self", "/jobs", Some("application/json"))];
    if let Some(c) = &next_cursor {
        let mut qs = vec![format!("limit={limit}"), format!("cursor={c}")];
        for s in q.status.iter().filter(|v| !v.is_empty()) {
            qs.push(format!("status={}", urlencode(s)));
        }
        for t in q.types.iter().filter(|v| !v.is_empty()) {
            qs.push(format!("type={}", urlencode(t)));
        }
        for (k, v) in [("processID", &q.process_id), ("run", &q.run), ("datetime", &q.datetime), ("createdAfter", &q.created_after), ("createdBefore", &q.created_before)] {
            if let Some(v) = v.as_deref().filter(|v| !v.is_empty()) {
                qs.push(format!("{k}={}", urlencode(v)));
            }
        }
        links.push(Link::new("next", format!("/jobs?{}", qs.join("&")), Some("application/json")));
    }
    Ok(JobList { jobs: items.iter().map(JobView::from).collect(), next_cursor, links })
}

fn urlencode(s: &str) -> String {
    s.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => (b as char).to_string(),
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// Cancel a job: a queued job is dismissed at once, a running one is stopped cooperatively
/// (its token here, and the store flag for other processes), a finished one is returned as is.
pub async fn cancel_job(ctx: &Ctx, id: &str) -> Result<JobView, ApiError> {
    check_id(id, "job")?;
    match ctx.store.request_cancel(id).await? {
        None => Err(ApiError::job_not_found(id)),
        Some(CancelOutcome::Dismissed(job, ev)) => {
            ctx.hub.publish(id, ev);
            ctx.hub.close(id);
            Ok(JobView::from(&job))
        }
        Some(CancelOutcome::Requested(job)) => {
            if let Some(t) = ctx.running.lock().unwrap_or_else(|e| e.into_inner()).get(id) {
                t.cancel();
            }
            Ok(JobView::from(&job))
        }
        Some(CancelOutcome::AlreadyFinished(job)) => Ok(JobView::from(&job)),
    }
}

/// Dismiss a job (OGC): cancel it if active, then remove its record, events and results.
pub async fn delete_job(ctx: &Ctx, id: &str) -> Result<JobView, ApiError> {
    check_id(id, "job")?;
    cancel_job(ctx, id).await?;
    let job = ctx.store.delete_job(id).await?.ok_or_else(|| ApiError::job_not_found(id))?;
    ctx.hub.close(id);
    // OGC dismiss: the answer is the job's status info with status `dismissed` (whatever it
    // was: the job and its results are gone).
    let mut rec = job;
    rec.status = JobStatus::Dismissed;
    rec.message = "dismissed".into();
    rec.updated_ms = now_ms();
    let mut view = JobView::from(&rec);
    view.links.clear();
    Ok(view)
}

/// The results of a successful job, as its request asked for them (`response`, `outputs`;
/// `ogc::shape_results`).
pub async fn get_results(ctx: &Ctx, id: &str) -> Result<Value, ApiError> {
    let (job, doc) = get_result_document(ctx, id).await?;
    crate::ogc::shape_results(&job.process_id, &job.request, doc)
}

/// One output of a successful job's results (`GET /jobs/{jobId}/results/{outputId}`).
pub async fn get_result_output(ctx: &Ctx, id: &str, output_id: &str) -> Result<Value, ApiError> {
    let (job, doc) = get_result_document(ctx, id).await?;
    crate::ogc::output_value(&job.process_id, &doc, output_id)
}

/// A successful job and its whole result document.
async fn get_result_document(ctx: &Ctx, id: &str) -> Result<(JobRecord, Value), ApiError> {
    check_id(id, "job")?;
    let job = ctx.store.get_job(id).await?.ok_or_else(|| ApiError::job_not_found(id))?;
    match job.status {
        JobStatus::Successful => {
            let doc = ctx
                .store
                .get_result(id)
                .await?
                .ok_or_else(|| ApiError::Internal(format!("job {id} is successful but its result is missing")))?;
            Ok((job, doc))
        }
        JobStatus::Accepted | JobStatus::Running => {
            Err(ApiError::NotReady(format!("job {id} is {}; results are available once it is successful", job.status.as_str())))
        }
        JobStatus::Failed | JobStatus::Dismissed => Err(ApiError::NotReady(format!(
            "job {id} is {} and has no results: {}",
            job.status.as_str(),
            job.error.map(|e| e.message).unwrap_or_default()
        ))),
    }
}

/// What a watch gives: the events still to come, or, when the job had already ended at or
/// before the resume point, nothing but its terminal status (REST answers 204, gRPC ends the
/// stream at once; both say the status in `x-job-status`).
#[derive(Debug)]
pub enum Watch {
    /// Events after the resume point, live ones following; ends after the terminal status event
    /// (a job deleted while watched ends with a synthesised `dismissed` status event), or, when
    /// the store stays unreadable for [`WATCH_STORE_OUTAGE`], with [`Watched::Interrupted`].
    Events(mpsc::Receiver<Watched>),
    /// The job had ended: no event remains after the resume point.
    Ended(JobStatus),
}

/// One item of a watch.
#[derive(Debug, Clone)]
pub enum Watched {
    /// The next event.
    Event(JobEvent),
    /// The watch cannot go on (the store has been unreadable for [`WATCH_STORE_OUTAGE`]); the
    /// last item. Resume after the last event received once the service is ready again (REST:
    /// an `interrupted` SSE event with a `retry:` hint; gRPC: UNAVAILABLE).
    Interrupted { reason: String },
}

/// How long a watcher rides out a store that cannot be read (it retries once a second) before
/// it ends the watch with [`Watched::Interrupted`] instead of holding the connection silently.
pub const WATCH_STORE_OUTAGE: std::time::Duration = std::time::Duration::from_secs(10);

/// Largest resume point: sequence numbers are stored as signed 64-bit integers.
pub const MAX_SEQUENCE: u64 = i64::MAX as u64;

/// A job's events after `after` (0 = from the start; otherwise the sequence of an event of the
/// job, the last one the client received), then live ones, in order without gaps or
/// duplicates; the stream ends after the terminal status event, when the job is deleted (with a
/// `dismissed` status event) or at shutdown. `field` names `after` in errors (`after`,
/// `Last-Event-ID`, `from_sequence`): a resume point past the job's last event is invalid.
///
/// The watcher subscribes to the live channel before replaying the store, forwards live events
/// that continue the sequence, re-reads the store on any gap (and once a second, which also
/// covers jobs run by another process), and skips what it has already sent.
pub async fn watch_job(ctx: &Arc<Ctx>, id: &str, after: u64, field: &str) -> Result<Watch, ApiError> {
    check_id(id, "job")?;
    if after > MAX_SEQUENCE {
        return Err(ApiError::invalid(field, format!("{after} is out of range: event sequence numbers are 1 to {MAX_SEQUENCE}")));
    }
    let live = ctx.hub.subscribe(id);
    // The job before its events: if it is terminal now, the events read next are complete.
    let job = ctx.store.get_job(id).await?.ok_or_else(|| ApiError::job_not_found(id))?;
    let mut pending = ctx.store.list_events(id, after.saturating_sub(1)).await?;
    if after > 0 {
        if pending.first().map(|e| e.sequence) != Some(after) {
            let last = ctx.store.list_events(id, 0).await?.last().map_or(0, |e| e.sequence);
            return Err(ApiError::invalid(
                field,
                format!("{after} is past the last event of job {id} ({last}); resume after an event received (0 = from the start)"),
            ));
        }
        pending.remove(0);
    }
    if pending.is_empty() && job.status.is_terminal() {
        drop(live);
        ctx.hub.drop_if_unwatched(id);
        return Ok(Watch::Ended(job.status));
    }
    let (tx, rx) = mpsc::channel::<Watched>(256);
    tokio::spawn(follow_job(ctx.clone(), job, live, after, pending, tx));
    Ok(Watch::Events(rx))
}

/// The watcher task of [`watch_job`]: send `pending` (the store's events after `after`), then
/// follow the live channel and the store until the terminal event. A store that fails is
/// retried at every tick; after [`WATCH_STORE_OUTAGE`] of failures the watch ends with
/// [`Watched::Interrupted`].
async fn follow_job(
    ctx: Arc<Ctx>,
    job: JobRecord,
    mut live: broadcast::Receiver<JobEvent>,
    after: u64,
    pending: Vec<JobEvent>,
    tx: mpsc::Sender<Watched>,
) {
    let id = job.id.clone();
    let mut last = after;
    let mut shutdown = ctx.shutdown.clone();
    let mut tick = tokio::time::interval(std::time::Duration::from_millis(1000));
    tick.tick().await;
    let mut events = pending;
    let mut failing_since: Option<std::time::Instant> = None;
    loop {
        for ev in events.drain(..) {
            if ev.sequence <= last {
                continue;
            }
            last = ev.sequence;
            let terminal = ev.is_terminal();
            if tx.send(Watched::Event(ev)).await.is_err() || terminal {
                return;
            }
        }
        let mut resync = false;
        let mut closed = false;
        tokio::select! {
            r = live.recv() => match r {
                Ok(ev) if ev.sequence <= last => {}
                Ok(ev) if ev.sequence == last + 1 => events.push(ev),
                Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => resync = true,
                Err(broadcast::error::RecvError::Closed) => (resync, closed) = (true, true),
            },
            _ = tick.tick() => resync = true,
            _ = shutdown.changed() => return,
            _ = tx.closed() => return,
        }
        if resync {
            if closed {
                // Before re-reading the store, so nothing written meanwhile is missed.
                live = ctx.hub.subscribe(&id);
            }
            let read = match ctx.store.list_events(&id, last).await {
                Ok(e) if e.is_empty() => ctx.store.get_job(&id).await.map(|j| (e, j.is_some())),
                Ok(e) => Ok((e, true)),
                Err(e) => Err(e),
            };
            match read {
                Ok((_, false)) => {
                    // Deleted while watched: its events are gone; say so with a terminal event.
                    let _ = tx.send(Watched::Event(deleted_event(&job, last + 1))).await;
                    drop(live);
                    ctx.hub.drop_if_unwatched(&id);
                    return;
                }
                Ok((e, true)) => {
                    failing_since = None;
                    events = e;
                }
                Err(e) => {
                    let since = *failing_since.get_or_insert_with(std::time::Instant::now);
                    if since.elapsed() >= WATCH_STORE_OUTAGE {
                        tracing::warn!(job = %id, error = %e, "watch interrupted: the store has been unreadable for {WATCH_STORE_OUTAGE:?}");
                        let reason = format!("the job store has been unreadable for {} s ({e}); resume after event {last} when the service is ready", WATCH_STORE_OUTAGE.as_secs());
                        let _ = tx.send(Watched::Interrupted { reason }).await;
                        return;
                    }
                }
            }
        }
    }
}

/// The terminal status event a watcher of a deleted job ends with (not stored: the job and its
/// events are gone).
fn deleted_event(job: &JobRecord, sequence: u64) -> JobEvent {
    let now = now_ms();
    let mut rec = job.clone();
    rec.status = JobStatus::Dismissed;
    rec.message = "the job was deleted".into();
    rec.updated_ms = now;
    rec.finished_ms.get_or_insert(now);
    let mut view = JobView::from(&rec);
    view.links.clear();
    JobEvent { sequence, kind: "status".into(), data: serde_json::to_value(view).unwrap_or(Value::Null), time: rfc3339(now) }
}

/// Reply to run creation and batches.
pub type RunView = RunSummary;

fn strip_empty(s: &mut Option<Stream>) {
    if s.as_ref().is_some_and(|s| s.columns.is_empty() && s.t.is_empty() && s.values.is_empty()) {
        *s = None;
    }
}

fn check_run_size(ctx: &Ctx, samples: u64, field: &str) -> Result<(), ApiError> {
    if samples > ctx.config.max_run_samples {
        return Err(ApiError::TooLarge {
            field: field.into(),
            reason: format!("the run would hold {samples} samples, over the limit of {} (SDPGD_MAX_RUN_SAMPLES)", ctx.config.max_run_samples),
        });
    }
    Ok(())
}

/// Create a run, whole (closed, validated) or open for batches (empty streams allowed).
pub async fn create_run(ctx: &Ctx, mut run: Run, open: bool) -> Result<RunView, ApiError> {
    for s in [&mut run.inputs, &mut run.dvl_velocity, &mut run.ranges, &mut run.attitude, &mut run.depth, &mut run.positions] {
        strip_empty(s);
    }
    if let Some(gt) = &mut run.ground_truth {
        for s in [&mut gt.position, &mut gt.attitude, &mut gt.ranges, &mut gt.seabed, &mut gt.current] {
            strip_empty(s);
        }
    }
    run.validate()?;
    check_run_size(ctx, run.sample_count() as u64, "run")?;
    let id = uuid::Uuid::now_v7().to_string();
    Ok(ctx.store.create_run(&id, &run, open).await?)
}

/// Append a batch to an open run (all or nothing).
pub async fn append_run_batch(ctx: &Ctx, id: &str, batch: RunBatch) -> Result<RunView, ApiError> {
    check_id(id, "run")?;
    match ctx.store.append_batch(id, &batch, ctx.config.max_run_samples).await? {
        AppendOutcome::Appended(s) => Ok(s),
        AppendOutcome::NotFound => Err(ApiError::run_not_found(id)),
        AppendOutcome::Closed => Err(ApiError::Conflict(format!("run {id} is closed; it takes no more batches"))),
        AppendOutcome::Invalid(e) => Err(e.into()),
        AppendOutcome::TooLarge { samples, limit } => Err(ApiError::TooLarge {
            field: "batch".into(),
            reason: format!("the run would hold {samples} samples, over the limit of {limit} (SDPGD_MAX_RUN_SAMPLES)"),
        }),
    }
}

/// Close a run.
pub async fn close_run(ctx: &Ctx, id: &str) -> Result<RunView, ApiError> {
    check_id(id, "run")?;
    ctx.store.close_run(id).await?.ok_or_else(|| ApiError::run_not_found(id))
}

/// A run's summary.
pub async fn get_run(ctx: &Ctx, id: &str) -> Result<RunView, ApiError> {
    check_id(id, "run")?;
    ctx.store.get_run(id).await?.ok_or_else(|| ApiError::run_not_found(id))
}

/// A run with its data.
pub async fn get_run_data(ctx: &Ctx, id: &str) -> Result<(RunView, Run), ApiError> {
    check_id(id, "run")?;
    ctx.store.get_run_data(id).await?.ok_or_else(|| ApiError::run_not_found(id))
}

/// A page of runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunList {
    pub runs: Vec<RunSummary>,
    pub next_cursor: Option<String>,
    pub links: Vec<Link>,
}

/// Runs, newest first.
pub async fn list_runs(ctx: &Ctx, limit: Option<usize>, cursor: Option<String>) -> Result<RunList, ApiError> {
    let limit = limit_of(limit)?;
    let cursor = cursor.filter(|c| !c.is_empty());
    if let Some(c) = &cursor {
        crate::store::decode_cursor(c).ok_or_else(|| ApiError::invalid("cursor", "not a cursor returned by this service"))?;
    }
    let page = ctx.store.list_runs(limit, cursor.as_deref()).await?;
    let mut links = vec![Link::new("self", "/runs", Some("application/json"))];
    if let Some(c) = &page.next_cursor {
        links.push(Link::new("next", format!("/runs?limit={limit}&cursor={c}"), Some("application/json")));
    }
    Ok(RunList { runs: page.items, next_cursor: page.next_cursor, links })
}

/// Delete a run.
pub async fn delete_run(ctx: &Ctx, id: &str) -> Result<(), ApiError> {
    check_id(id, "run")?;
    if ctx.store.delete_run(id).await? { Ok(()) } else { Err(ApiError::run_not_found(id)) }
}

/// Import a recording (ROS1 bag or MCAP) into a closed run with `runs::import::import`.
/// `overrides` are the importer's `key=value` options (`name`, `format`, topic roles such as
/// `dvl=/rov/dvl`, …) in order; a bad option is 400 with its name, a recording that cannot be
/// used is 422 with the reason.
pub async fn import_run(ctx: &Ctx, bytes: Vec<u8>, overrides: Vec<(String, String)>) -> Result<RunView, ApiError> {
    use crate::runs::import::{ImportOptions, import};
    if bytes.len() > ctx.config.max_body_bytes {
        return Err(ApiError::TooLarge { field: "body".into(), reason: format!("over {} bytes", ctx.config.max_body_bytes) });
    }
    if bytes.is_empty() {
        return Err(ApiError::invalid("body", "empty; send the recording's bytes"));
    }
    let mut opts = ImportOptions::default();
    opts.apply_overrides(overrides.iter().map(|(k, v)| (k.as_str(), v.as_str())))
        .map_err(|e| ApiError::invalid(e.field().unwrap_or_else(|| "options".into()), e.to_string()))?;
    let imported = tokio::task::spawn_blocking(move || {
        exec::guarded(|| import(&bytes, &opts)).map_err(|m| ApiError::Internal(format!("importer failed: {m}")))
    })
    .await
    .map_err(|e| ApiError::Internal(format!("import task: {e}")))??;
    let imported = imported.map_err(|e| {
        let field = e.field().unwrap_or_else(|| "body".into());
        if e.is_option_error() { ApiError::invalid(field, e.to_string()) } else { ApiError::unprocessable(field, format!("{} ({})", e, e.code())) }
    })?;
    create_run(ctx, imported.run, false).await
}

/// Store a vehicle model with run `id`: identified (`identify`, from this run or from
/// `identify.from_run`, e.g. a chirp run) or given (`model`). The model's inputs must be the
/// run's input columns; jobs on the run then use it (`"model": "auto"` or `"run"`) at its
/// sample rate. Identification runs on a blocking thread.
pub async fn set_run_model(ctx: &Ctx, id: &str, req: RunModelRequest) -> Result<RunModelView, ApiError> {
    use crate::runs::VehicleModel;
    use crate::runs::problem::{IdentifySpec, identify_model};
    check_id(id, "run")?;
    let (_, target) = ctx.store.get_run_data(id).await?.ok_or_else(|| ApiError::run_not_found(id))?;
    let (model, identification, identified_from) = match (req.identify, req.model) {
        (Some(spec), None) => {
            let spec: IdentifySpec = decode_json(spec, "identify")?;
            let source = match &spec.from_run {
                Some(from) if from != id => {
                    check_id(from, "identify.from_run")?;
                    let (_, r) = ctx.store.get_run_data(from).await?.ok_or_else(|| ApiError::UnknownReference { field: "identify.from_run".into(), what: "run", id: from.clone() })?;
                    r
                }
                _ => target.clone(),
            };
            let from = spec.from_run.clone().unwrap_or_else(|| id.to_string());
            let (m, report) = tokio::task::spawn_blocking(move || exec::guarded(|| identify_model(&source, &spec)))
                .await
                .map_err(|e| ApiError::Internal(format!("identification task: {e}")))?
                .map_err(|m| ApiError::Internal(format!("identification failed: {m}")))??;
            (m, Some(report), Some(from))
        }
        (None, Some(m)) => {
            let mut m: VehicleModel = decode_json(m, "model")?;
            m.source.get_or_insert_with(|| "given".into());
            (m, None, None)
        }
        _ => return Err(ApiError::invalid("identify", "give exactly one of `identify` (identify the model) and `model` (store it as given)")),
    };
    if let Some(inputs) = &target.inputs {
        if inputs.columns != model.inputs {
            return Err(ApiError::invalid(
                "model.inputs",
                format!("the model's inputs {:?} are not the run's input columns {:?}", model.inputs, inputs.columns),
            ));
        }
    }
    match ctx.store.set_run_model(id, Some(&model)).await? {
        ModelOutcome::Set(run) => Ok(RunModelView { run, model, identification, identified_from }),
        ModelOutcome::NotFound => Err(ApiError::run_not_found(id)),
        ModelOutcome::Invalid(e) => Err(e.into()),
    }
}

/// The vehicle model stored with run `id` (404 when the run has none).
pub async fn get_run_model(ctx: &Ctx, id: &str) -> Result<RunModelView, ApiError> {
    let (run, data) = get_run_data(ctx, id).await?;
    let model = data.model.ok_or_else(|| ApiError::NotFound { what: "model of run", id: id.into() })?;
    Ok(RunModelView { run, model, identification: None, identified_from: None })
}

/// Remove the vehicle model stored with run `id` (jobs identify one again).
pub async fn delete_run_model(ctx: &Ctx, id: &str) -> Result<RunView, ApiError> {
    check_id(id, "run")?;
    match ctx.store.set_run_model(id, None).await? {
        ModelOutcome::Set(run) => Ok(run),
        ModelOutcome::NotFound => Err(ApiError::run_not_found(id)),
        ModelOutcome::Invalid(e) => Err(e.into()),
    }
}
