//! The one error type of the core operations, mapped once to HTTP (RFC 7807 problem details)
//! and once to gRPC status codes.

use axum::http::StatusCode;
use serde::Serialize;

/// Base of the problem-type URIs (`type` of RFC 7807 bodies).
pub const PROBLEM_TYPE_BASE: &str = "https://sdpgd.dev/problems/";

/// Why an operation failed. Every variant that is about the request names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ApiError {
    /// Malformed or invalid input; `field` is the JSON path (e.g. `inputs.problem.measurements`).
    #[error("{field}: {reason}")]
    InvalidInput { field: String, reason: String },
    /// Valid input the service cannot act on (e.g. a feature not available yet).
    #[error("{field}: {reason}")]
    Unprocessable { field: String, reason: String },
    /// An unknown id.
    #[error("{what} `{id}` not found")]
    NotFound { what: &'static str, id: String },
    /// An unknown id named inside a request (e.g. `inputs.run`): HTTP 400 naming the field (the
    /// request is bad, the route exists), gRPC NOT_FOUND with `x-field` (as the proto says for
    /// unknown ids).
    #[error("{field}: {what} `{id}` not found")]
    UnknownReference { field: String, what: &'static str, id: String },
    /// Results requested before the job has them.
    #[error("{0}")]
    NotReady(String),
    /// The same idempotency key with a different request.
    #[error("idempotency key `{key}` was used with a different request (job {job_id})")]
    IdempotencyConflict { key: String, job_id: String },
    /// A run that is closed cannot take more batches.
    #[error("{0}")]
    Conflict(String),
    /// The job queue is full; retry after the given seconds.
    #[error("the job queue is full ({max_queued} queued jobs); retry in {retry_after_s} s")]
    QueueFull { max_queued: usize, retry_after_s: u64 },
    /// A body or run over a size limit.
    #[error("{field}: {reason}")]
    TooLarge { field: String, reason: String },
    /// Missing or wrong bearer token.
    #[error("missing or invalid bearer token")]
    Unauthenticated,
    /// The store or another dependency is unavailable.
    #[error("service unavailable: {0}")]
    Unavailable(String),
    /// A bug or an unexpected failure.
    #[error("internal error: {0}")]
    Internal(String),
    /// The store's data is damaged (a server fault: retrying does not help; restore a backup).
    #[error("the store is damaged: {0}")]
    StoreDamaged(String),
}

impl ApiError {
    /// Bad input at `field`.
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ApiError::InvalidInput { field: field.into(), reason: reason.into() }
    }
    /// Valid but unprocessable input at `field`.
    pub fn unprocessable(field: impl Into<String>, reason: impl Into<String>) -> Self {
        ApiError::Unprocessable { field: field.into(), reason: reason.into() }
    }
    /// Unknown job id.
    pub fn job_not_found(id: &str) -> Self {
        ApiError::NotFound { what: "job", id: id.into() }
    }
    /// Unknown run id.
    pub fn run_not_found(id: &str) -> Self {
        ApiError::NotFound { what: "run", id: id.into() }
    }

    /// Stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            ApiError::InvalidInput { .. } => "invalid_input",
            ApiError::Unprocessable { .. } => "unprocessable",
            ApiError::NotFound { .. } => "not_found",
            ApiError::UnknownReference { .. } => "unknown_reference",
            ApiError::NotReady(_) => "not_ready",
            ApiError::IdempotencyConflict { .. } => "idempotency_conflict",
            ApiError::Conflict(_) => "conflict",
            ApiError::QueueFull { .. } => "queue_full",
            ApiError::TooLarge { .. } => "too_large",
            ApiError::Unauthenticated => "unauthenticated",
            ApiError::Unavailable(_) => "unavailable",
            ApiError::Internal(_) => "internal",
            ApiError::StoreDamaged(_) => "store_damaged",
        }
    }

    /// Short title of the problem type.
    pub fn title(&self) -> &'static str {
        match self {
            ApiError::InvalidInput { .. } => "Invalid input",
            ApiError::Unprocessable { .. } => "Unprocessable request",
            ApiError::NotFound { .. } => "Not found",
            ApiError::UnknownReference { .. } => "Unknown reference",
            ApiError::NotReady(_) => "Results not ready",
            ApiError::IdempotencyConflict { .. } => "Idempotency key conflict",
            ApiError::Conflict(_) => "Conflict",
            ApiError::QueueFull { .. } => "Queue full",
            ApiError::TooLarge { .. } => "Payload too large",
            ApiError::Unauthenticated => "Unauthenticated",
            ApiError::Unavailable(_) => "Service unavailable",
            ApiError::Internal(_) => "Internal error",
            ApiError::StoreDamaged(_) => "Store damaged",
        }
    }

    /// The JSON path of the offending field, when known.
    pub fn field(&self) -> Option<&str> {
        match self {
            ApiError::InvalidInput { field, .. }
            | ApiError::Unprocessable { field, .. }
            | ApiError::TooLarge { field, .. }
            | ApiError::UnknownReference { field, .. } => Some(field),
            _ => None,
        }
    }

    /// The HTTP status of this error.
    pub fn http_status(&self) -> StatusCode {
        match self {
            ApiError::InvalidInput { .. } | ApiError::UnknownReference { .. } => StatusCode::BAD_REQUEST,
            ApiError::Unprocessable { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::NotFound { .. } | ApiError::NotReady(_) => StatusCode::NOT_FOUND,
            ApiError::IdempotencyConflict { .. } | ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::QueueFull { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::Unauthenticated => StatusCode::UNAUTHORIZED,
            ApiError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) | ApiError::StoreDamaged(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    /// The gRPC code of this error.
    pub fn grpc_code(&self) -> tonic::Code {
        use tonic::Code;
        match self {
            ApiError::InvalidInput { .. } => Code::InvalidArgument,
            ApiError::Unprocessable { .. } => Code::FailedPrecondition,
            ApiError::NotFound { .. } | ApiError::UnknownReference { .. } => Code::NotFound,
            ApiError::NotReady(_) => Code::FailedPrecondition,
            ApiError::IdempotencyConflict { .. } => Code::Aborted,
            ApiError::Conflict(_) => Code::FailedPrecondition,
            ApiError::QueueFull { .. } | ApiError::TooLarge { .. } => Code::ResourceExhausted,
            ApiError::Unauthenticated => Code::Unauthenticated,
            ApiError::Unavailable(_) => Code::Unavailable,
            ApiError::Internal(_) => Code::Internal,
            ApiError::StoreDamaged(_) => Code::DataLoss,
        }
    }

    /// Seconds to wait before retrying, for a full queue.
    pub fn retry_after_s(&self) -> Option<u64> {
        match self {
            ApiError::QueueFull { retry_after_s, .. } => Some(*retry_after_s),
            _ => None,
        }
    }

    /// The problem type URI: the OGC API – Processes exception type for an unknown job or
    /// process and for results not ready, ours otherwise.
    pub fn type_uri(&self) -> String {
        let ogc = |t: &str| format!("{}{t}", crate::ogc::EXCEPTION_BASE);
        match self {
            ApiError::NotFound { what: "job", .. } => ogc("no-such-job"),
            ApiError::NotFound { what: "process", .. } => ogc("no-such-process"),
            ApiError::NotReady(_) => ogc("result-not-ready"),
            _ => format!("{PROBLEM_TYPE_BASE}{}", self.code()),
        }
    }

    /// The RFC 7807 body.
    pub fn problem_details(&self) -> ProblemDetails {
        ProblemDetails {
            type_uri: self.type_uri(),
            title: self.title().to_string(),
            status: self.http_status().as_u16(),
            detail: self.to_string(),
            code: self.code().to_string(),
            field: self.field().map(str::to_string),
        }
    }
}

/// RFC 7807 problem details, as every REST error body.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct ProblemDetails {
    /// Problem type URI.
    #[serde(rename = "type")]
    pub type_uri: String,
    /// Short title of the problem type.
    pub title: String,
    /// HTTP status code.
    pub status: u16,
    /// What went wrong, naming the field and reason.
    pub detail: String,
    /// Machine-readable code.
    pub code: String,
    /// JSON path of the offending field, when known.
    pub field: Option<String>,
}

impl axum::response::IntoResponse for ApiError {
    fn into_response(self) -> axum::response::Response {
        let status = self.http_status();
        let mut resp = (status, axum::Json(self.problem_details())).into_response();
        resp.headers_mut().insert(
            axum::http::header::CONTENT_TYPE,
            axum::http::HeaderValue::from_static("application/problem+json"),
        );
        if let Some(s) = self.retry_after_s() {
            resp.headers_mut().insert(axum::http::header::RETRY_AFTER, axum::http::HeaderValue::from(s));
        }
        resp
    }
}

impl From<ApiError> for tonic::Status {
    fn from(e: ApiError) -> Self {
        let mut status = tonic::Status::new(e.grpc_code(), e.to_string());
        if let Some(f) = e.field() {
            if let Ok(v) = f.parse() {
                status.metadata_mut().insert("x-field", v);
            }
        }
        if let Some(s) = e.retry_after_s() {
            if let Ok(v) = s.to_string().parse() {
                status.metadata_mut().insert("retry-after", v);
            }
        }
        status
    }
}

impl From<crate::store::StoreError> for ApiError {
    fn from(e: crate::store::StoreError) -> Self {
        use crate::store::StoreError;
        match e {
            StoreError::Unavailable(m) => ApiError::Unavailable(m),
            StoreError::Corrupt(m) => ApiError::StoreDamaged(m),
        }
    }
}

impl From<crate::runs::RunError> for ApiError {
    fn from(e: crate::runs::RunError) -> Self {
        ApiError::InvalidInput { field: e.field, reason: e.reason }
    }
}

/// Decode JSON into `T`, reporting the failing JSON path under `prefix`.
pub fn decode_json<T: serde::de::DeserializeOwned>(value: serde_json::Value, prefix: &str) -> Result<T, ApiError> {
    serde_path_to_error::deserialize(&value).map_err(|e| {
        let path = e.path().to_string();
        let mut inner = if path == "." { String::new() } else { path };
        let reason = e.into_inner().to_string();
        if let Some(member) = unknown_member_below(&value, &inner, &reason) {
            inner = join_path(&inner, member);
        }
        ApiError::invalid(join_path(prefix, &inner), reason)
    })
}

/// The member serde calls unknown (`unknown field `x`, …`) when it is a member of the object
/// at `path` rather than `path` itself: serde buffers an internally tagged enum's members
/// before it decodes the variant, so the path of an unknown member of, say, a warm start stops
/// at `warm_start` (of a plain struct it ends at the member).
fn unknown_member_below<'a>(value: &serde_json::Value, path: &str, reason: &'a str) -> Option<&'a str> {
    let member = reason.strip_prefix("unknown field `")?.split('`').next()?;
    let at = path_value(value, path)?;
    at.as_object().is_some_and(|o| o.contains_key(member)).then_some(member)
}

/// The value at a path as [`serde_path_to_error`] prints it (`a.b[2].c`).
fn path_value<'v>(mut v: &'v serde_json::Value, path: &str) -> Option<&'v serde_json::Value> {
    for part in path.split('.').filter(|p| !p.is_empty()) {
        let (key, indices) = part.split_once('[').unwrap_or((part, ""));
        if !key.is_empty() {
            v = v.get(key)?;
        }
        for index in indices.split('[').filter(|i| !i.is_empty()) {
            v = v.get(index.trim_end_matches(']').parse::<usize>().ok()?)?;
        }
    }
    Some(v)
}

/// Parse JSON text into a value, reporting line and column.
pub fn parse_json_text(text: &[u8], field: &str) -> Result<serde_json::Value, ApiError> {
    serde_json::from_slice(text).map_err(|e| ApiError::invalid(field, format!("invalid JSON: {e}")))
}

/// `prefix.inner` (either may be empty).
pub fn join_path(prefix: &str, inner: &str) -> String {
    match (prefix.is_empty(), inner.is_empty()) {
        (true, _) => inner.to_string(),
        (_, true) => prefix.to_string(),
        _ if inner.starts_with('[') => format!("{prefix}{inner}"),
        _ => format!("{prefix}.{inner}"),
    }
}

#[cfg(test)]
mod tests {
    use super::decode_json;
    use serde_json::json;

    /// An unknown member is named by its path, inside a plain struct and inside an internally
    /// tagged enum alike (where serde's path stops at the enum).
    #[test]
    fn an_unknown_member_is_named_by_its_path() {
        let field = |v: serde_json::Value| decode_json::<estimator::SolveSettings>(v, "settings").unwrap_err().field().map(str::to_string);
        assert_eq!(field(json!({"gd": {"max_iterations": 3}})).as_deref(), Some("settings.gd.max_iterations"));
        assert_eq!(field(json!({"warm_start": {"kind": "sdp_batched", "batch_sise": 3}})).as_deref(), Some("settings.warm_start.batch_sise"));
        assert_eq!(field(json!({"warm_start": {"kind": "smoother", "batch_size": 3}})).as_deref(), Some("settings.warm_start.batch_size"));
        assert_eq!(field(json!({"noise_scale": {"kind": "evidence", "factor": 2}})).as_deref(), Some("settings.noise_scale.factor"));
        assert_eq!(field(json!({"colour": 1})).as_deref(), Some("settings.colour"));
        #[derive(serde::Deserialize, Debug)]
        #[allow(dead_code)]
        struct Rows {
            rows: Vec<estimator::WarmStart>,
        }
        let e = decode_json::<Rows>(json!({"rows": [{"kind": "smoother"}, {"kind": "prior_mean", "x": 1}]}), "").unwrap_err();
        assert_eq!(e.field(), Some("rows[1].x"));
    }
}
