//! Decoding of job, event and run rows, shared by the SQLite and PostgreSQL stores (the two
//! schemas have the same columns and types: integers as BIGINT / INTEGER, JSON as text).

use sqlx::Row;

use super::StoreError;
use crate::model::{JobEvent, JobRecord, RunState, RunSummary, rfc3339};
use crate::runs::{Frame, GeodeticOrigin};

/// A row of either database, read column by column (every column is an `i64` or a `String`).
pub(super) trait StoreRow {
    /// A nullable integer column.
    fn column_opt_i64(&self, col: &str) -> Result<Option<i64>, StoreError>;
    /// A nullable text column.
    fn column_opt_str(&self, col: &str) -> Result<Option<String>, StoreError>;
}

macro_rules! store_row {
    ($row:ty) => {
        impl StoreRow for $row {
            fn column_opt_i64(&self, col: &str) -> Result<Option<i64>, StoreError> {
                self.try_get::<Option<i64>, _>(col).map_err(|e| StoreError::Corrupt(format!("{col}: {e}")))
            }
            fn column_opt_str(&self, col: &str) -> Result<Option<String>, StoreError> {
                self.try_get::<Option<String>, _>(col).map_err(|e| StoreError::Corrupt(format!("{col}: {e}")))
            }
        }
    };
}
store_row!(sqlx::sqlite::SqliteRow);
store_row!(sqlx::postgres::PgRow);

pub(super) fn opt_i64<R: StoreRow>(row: &R, col: &str) -> Result<Option<i64>, StoreError> {
    row.column_opt_i64(col)
}
pub(super) fn get_i64<R: StoreRow>(row: &R, col: &str) -> Result<i64, StoreError> {
    row.column_opt_i64(col)?.ok_or_else(|| StoreError::Corrupt(format!("{col}: unexpected NULL")))
}
pub(super) fn get_str<R: StoreRow>(row: &R, col: &str) -> Result<String, StoreError> {
    row.column_opt_str(col)?.ok_or_else(|| StoreError::Corrupt(format!("{col}: unexpected NULL")))
}
pub(super) fn opt_str<R: StoreRow>(row: &R, col: &str) -> Result<Option<String>, StoreError> {
    row.column_opt_str(col)
}

pub(super) fn job_from_row<R: StoreRow>(row: &R) -> Result<JobRecord, StoreError> {
    let status: String = get_str(row, "status")?;
    let request: String = get_str(row, "request")?;
    let runs: String = get_str(row, "runs")?;
    let error = opt_str(row, "error")?;
    Ok(JobRecord {
        id: get_str(row, "id")?,
        process_id: get_str(row, "process_id")?,
        status: status.parse().map_err(StoreError::Corrupt)?,
        message: get_str(row, "message")?,
        request: serde_json::from_str(&request).map_err(|e| StoreError::Corrupt(format!("request: {e}")))?,
        request_hash: get_str(row, "request_hash")?,
        idempotency_key: opt_str(row, "idempotency_key")?,
        runs: serde_json::from_str(&runs).map_err(|e| StoreError::Corrupt(format!("runs: {e}")))?,
        created_ms: get_i64(row, "created_ms")?,
        started_ms: opt_i64(row, "started_ms")?,
        finished_ms: opt_i64(row, "finished_ms")?,
        updated_ms: get_i64(row, "updated_ms")?,
        progress: get_i64(row, "progress")?.clamp(0, 100) as u8,
        attempts: get_i64(row, "attempts")?.max(0) as u32,
        error: match error {
            Some(e) => Some(serde_json::from_str(&e).map_err(|e| StoreError::Corrupt(format!("error: {e}")))?),
            None => None,
        },
        lease_owner: opt_str(row, "lease_owner")?,
        lease_expires_ms: opt_i64(row, "lease_expires_ms")?,
        cancel_requested: get_i64(row, "cancel_requested")? != 0,
        request_id: opt_str(row, "request_id")?,
    })
}

pub(super) fn event_from_row<R: StoreRow>(row: &R) -> Result<JobEvent, StoreError> {
    let data: String = get_str(row, "data")?;
    Ok(JobEvent {
        sequence: get_i64(row, "seq")? as u64,
        kind: get_str(row, "kind")?,
        data: serde_json::from_str(&data).map_err(|e| StoreError::Corrupt(format!("event data: {e}")))?,
        time: rfc3339(get_i64(row, "time_ms")?),
    })
}

pub(super) fn run_from_row<R: StoreRow>(row: &R) -> Result<RunSummary, StoreError> {
    let status = get_str(row, "status")?;
    let streams = get_str(row, "streams")?;
    Ok(RunSummary {
        id: get_str(row, "id")?,
        name: get_str(row, "name")?,
        status: if status == "open" { RunState::Open } else { RunState::Closed },
        samples: get_i64(row, "samples")? as u64,
        batches: get_i64(row, "batches")? as u64,
        created: rfc3339(get_i64(row, "created_ms")?),
        updated: rfc3339(get_i64(row, "updated_ms")?),
        streams: serde_json::from_str(&streams).map_err(|e| StoreError::Corrupt(format!("streams: {e}")))?,
    })
}

/// A run's frame and origin from the JSON text of its data's `frame` and `origin` members
/// (columns `frame` and `origin`; NULL where the member is absent: the defaults).
pub(super) fn place_from_row<R: StoreRow>(row: &R) -> Result<(Frame, Option<GeodeticOrigin>), StoreError> {
    let frame = match opt_str(row, "frame")? {
        Some(t) => serde_json::from_str(&t).map_err(|e| StoreError::Corrupt(format!("run data frame: {e}")))?,
        None => Frame::default(),
    };
    let origin = match opt_str(row, "origin")? {
        Some(t) => serde_json::from_str(&t).map_err(|e| StoreError::Corrupt(format!("run data origin: {e}")))?,
        None => None,
    };
    Ok((frame, origin))
}
