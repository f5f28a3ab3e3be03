//! Jobs, events and run records as the core keeps them, and their API views.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// The processes the service runs.
pub const PROCESSES: [&str; 6] = ["sdpgd", "smoother", "smoothing-spline", "sonar-slam", "sonar-slam-prefiltered", "survey-grid"];

/// Lifecycle of a job (OGC API – Processes statuses).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    /// Committed to the queue, waiting for a worker.
    Accepted,
    /// A worker is solving it.
    Running,
    /// Finished with results.
    Successful,
    /// Finished without results.
    Failed,
    /// Cancelled.
    Dismissed,
}

impl JobStatus {
    /// Every status, for metrics.
    pub const ALL: [JobStatus; 5] =
        [JobStatus::Accepted, JobStatus::Running, JobStatus::Successful, JobStatus::Failed, JobStatus::Dismissed];

    /// The status as stored and shown.
    pub fn as_str(self) -> &'static str {
        match self {
            JobStatus::Accepted => "accepted",
            JobStatus::Running => "running",
            JobStatus::Successful => "successful",
            JobStatus::Failed => "failed",
            JobStatus::Dismissed => "dismissed",
        }
    }
    /// Whether the job has finished.
    pub fn is_terminal(self) -> bool {
        matches!(self, JobStatus::Successful | JobStatus::Failed | JobStatus::Dismissed)
    }
}

impl std::str::FromStr for JobStatus {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "accepted" => JobStatus::Accepted,
            "running" => JobStatus::Running,
            "successful" => JobStatus::Successful,
            "failed" => JobStatus::Failed,
            "dismissed" => JobStatus::Dismissed,
            other => return Err(format!("unknown status `{other}` (accepted, running, successful, failed, dismissed)")),
        })
    }
}

/// Why a job failed or was dismissed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobErrorInfo {
    /// Human-readable reason.
    pub message: String,
    /// Machine-readable code (`invalid_problem`, `solver_error`, `cancelled`, `attempts_exhausted`, …).
    pub code: String,
    /// Problem type URI.
    #[serde(rename = "type")]
    pub type_uri: String,
    /// Link to more information.
    pub link: Option<String>,
}

impl JobErrorInfo {
    /// An error with `code` and `message`.
    pub fn new(code: &str, message: impl Into<String>) -> Self {
        JobErrorInfo {
            message: message.into(),
            code: code.to_string(),
            type_uri: format!("{}{code}", crate::error::PROBLEM_TYPE_BASE),
            link: None,
        }
    }
}

/// A job as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct JobRecord {
    pub id: String,
    pub process_id: String,
    pub status: JobStatus,
    pub message: String,
    /// The execute request (JSON) as accepted.
    pub request: serde_json::Value,
    /// Hash of the canonical request, for idempotency.
    pub request_hash: String,
    pub idempotency_key: Option<String>,
    /// Runs the job reads.
    pub runs: Vec<String>,
    /// Milliseconds since the Unix epoch.
    pub created_ms: i64,
    pub started_ms: Option<i64>,
    pub finished_ms: Option<i64>,
    pub updated_ms: i64,
    /// 0–100.
    pub progress: u8,
    pub attempts: u32,
    pub error: Option<JobErrorInfo>,
    pub lease_owner: Option<String>,
    pub lease_expires_ms: Option<i64>,
    pub cancel_requested: bool,
    /// The request id of the submitting request (`x-request-id`), carried into job logs.
    pub request_id: Option<String>,
}

/// A job to insert.
#[derive(Clone, Debug)]
pub struct NewJob {
    pub id: String,
    pub process_id: String,
    pub request: serde_json::Value,
    pub request_hash: String,
    pub idempotency_key: Option<String>,
    pub runs: Vec<String>,
    pub created_ms: i64,
    pub request_id: Option<String>,
}

/// One persisted job event.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobEvent {
    /// Monotonic per-job sequence number, from 1.
    pub sequence: u64,
    /// `status`, `progress`, `row_result`, `profile`, `grid` or `completed`.
    #[serde(rename = "type")]
    pub kind: String,
    /// The event's data.
    #[schema(value_type = Object)]
    pub data: serde_json::Value,
    /// RFC 3339 time.
    pub time: String,
}

impl JobEvent {
    /// Whether this is the last event of its job (a status event with a terminal status).
    pub fn is_terminal(&self) -> bool {
        self.kind == "status"
            && self
                .data
                .get("status")
                .and_then(|s| s.as_str())
                .and_then(|s| s.parse::<JobStatus>().ok())
                .is_some_and(JobStatus::is_terminal)
    }
}

/// A link (OGC style).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Link {
    pub href: String,
    pub rel: String,
    #[serde(rename = "type", skip_serializing_if = "Option::is_none")]
    pub media_type: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub title: Option<String>,
}

impl Link {
    /// A link with `rel` to `href`.
    pub fn new(rel: &str, href: impl Into<String>, media_type: Option<&str>) -> Self {
        Link { href: href.into(), rel: rel.into(), media_type: media_type.map(str::to_string), title: None }
    }
}

/// A job's status info (OGC statusInfo plus ours).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct JobView {
    #[serde(rename = "jobID")]
    pub job_id: String,
    #[serde(rename = "processID")]
    pub process_id: String,
    /// Always `process`.
    #[serde(rename = "type")]
    pub kind: String,
    pub status: JobStatus,
    pub message: String,
    /// RFC 3339.
    pub created: String,
    pub started: Option<String>,
    pub finished: Option<String>,
    pub updated: String,
    /// 0–100.
    pub progress: u8,
    pub attempts: u32,
    pub error: Option<JobErrorInfo>,
    /// Runs the job reads.
    pub runs: Vec<String>,
    pub links: Vec<Link>,
}

/// RFC 3339 (UTC, milliseconds) of a Unix-epoch millisecond time.
pub fn rfc3339(ms: i64) -> String {
    chrono::DateTime::<chrono::Utc>::from_timestamp_millis(ms)
        .map(|t| t.to_rfc3339_opts(chrono::SecondsFormat::Millis, true))
        .unwrap_or_default()
}

/// Parse an RFC 3339 time into Unix-epoch milliseconds.
pub fn parse_rfc3339(s: &str) -> Option<i64> {
    chrono::DateTime::parse_from_rfc3339(s).ok().map(|t| t.timestamp_millis())
}

/// Now, in Unix-epoch milliseconds.
pub fn now_ms() -> i64 {
    chrono::Utc::now().timestamp_millis()
}

impl From<&JobRecord> for JobView {
    fn from(j: &JobRecord) -> Self {
        let base = format!("/jobs/{}", j.id);
        let mut links = vec![
            Link::new("self", base.clone(), Some("application/json")),
            Link::new("monitor", format!("{base}/events"), Some("text/event-stream")),
        ];
        if j.status == JobStatus::Successful {
            links.push(Link::new("http://www.opengis.net/def/rel/ogc/1.0/results", format!("{base}/results"), Some("application/json")));
        }
        JobView {
            job_id: j.id.clone(),
            process_id: j.process_id.clone(),
            kind: "process".into(),
            status: j.status,
            message: j.message.clone(),
            created: rfc3339(j.created_ms),
            started: j.started_ms.map(rfc3339),
            finished: j.finished_ms.map(rfc3339),
            updated: rfc3339(j.updated_ms),
            progress: j.progress,
            attempts: j.attempts,
            error: j.error.clone(),
            runs: j.runs.clone(),
            links,
        }
    }
}

/// Whether a run takes more batches.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RunState {
    /// Batches may be appended.
    Open,
    /// Complete.
    Closed,
}

impl RunState {
    /// As stored.
    pub fn as_str(self) -> &'static str {
        match self {
            RunState::Open => "open",
            RunState::Closed => "closed",
        }
    }
}

/// A run's summary as stored and shown.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunSummary {
    pub id: String,
    pub name: String,
    pub status: RunState,
    /// Total samples over all streams (entries, as counted for the size limit).
    pub samples: u64,
    /// Batches appended after creation.
    pub batches: u64,
    /// RFC 3339.
    pub created: String,
    pub updated: String,
    /// Names of the streams present.
    pub streams: Vec<String>,
}

/// `PUT /runs/{run_id}/model`: store a vehicle model with a run, identified or given. Exactly
/// one of the two fields.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunModelRequest {
    /// Identify it (`runs::problem::IdentifySpec`: `structure`, `from_run`, `rate_hz`, `input`,
    /// `start_s`, `end_s`, `identification_fraction`, `max_gap_s`; all optional).
    #[serde(default)]
    #[schema(value_type = Option<crate::runs::problem::IdentifySpec>)]
    pub identify: Option<serde_json::Value>,
    /// Store this model as given (the run's `model` format: `states`, `inputs`, `dt`, `A`, `B`,
    /// optional `source` and `velocity_frame`).
    #[serde(default)]
    #[schema(value_type = Option<crate::runs::VehicleModel>)]
    pub model: Option<serde_json::Value>,
}

impl TryFrom<serde_json::Value> for RunModelRequest {
    type Error = crate::error::ApiError;
    /// Decode a request body; an unknown top-level key is named as the field.
    fn try_from(v: serde_json::Value) -> Result<Self, Self::Error> {
        if let Some(o) = v.as_object() {
            if let Some(k) = o.keys().find(|k| !matches!(k.as_str(), "identify" | "model")) {
                return Err(crate::error::ApiError::invalid(k.clone(), "unknown field: a model request has `identify` or `model`"));
            }
        }
        crate::error::decode_json(v, "")
    }
}

/// A run's stored vehicle model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunModelView {
    /// The run it is stored with.
    pub run: RunSummary,
    /// The model (`states`, `inputs`, `dt`, `A`, `B`, `source`, `velocity_frame`).
    pub model: crate::runs::VehicleModel,
    /// The identification report (thesis Tables 5-1 / 5-2: fit % and RMSE per state on the
    /// identification and validation data, spectral radius, refinement), when identified by
    /// this request.
    #[schema(value_type = Option<Object>)]
    pub identification: Option<estimator::sysid::IdentificationReport>,
    /// The id of the run it was identified from, when identified by this request.
    pub identified_from: Option<String>,
}

/// A page of a listing with limit+1 pagination.
#[derive(Clone, Debug, PartialEq)]
pub struct Page<T> {
    pub items: Vec<T>,
    /// Cursor of the next page, when there is one.
    pub next_cursor: Option<String>,
}
