//! The durable store of jobs, events, results and runs, behind one trait ([`JobStore`]).
//!
//! The embedded implementation is SQLite ([`sqlite::SqliteStore`], WAL, a file in the data
//! directory, one process). [`postgres::PgStore`] implements the same trait on PostgreSQL for
//! several replicas sharing one database (row-lock claims, leases, LISTEN/NOTIFY event relay).
//! Both use the same schema (standard types, `$N` placeholders, `RETURNING`).
//!
//! Every state change of a job appends a `status` event in the same transaction, so the event log
//! always replays the job's whole history; the changed record and that event are returned so the
//! caller can publish the event live.

pub mod postgres;
mod rows;
pub mod sqlite;

use async_trait::async_trait;

use crate::model::{JobErrorInfo, JobEvent, JobRecord, JobStatus, NewJob, Page, RunSummary};
use crate::runs::{Frame, GeodeticOrigin, Run, RunBatch, RunError, VehicleModel};

/// A store failure (not a domain outcome).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StoreError {
    /// The database cannot be reached or refused the operation.
    #[error("store unavailable: {0}")]
    Unavailable(String),
    /// Stored data that cannot be decoded.
    #[error("corrupt record: {0}")]
    Corrupt(String),
}

/// What inserting a job did.
#[derive(Debug, Clone)]
pub enum InsertOutcome {
    /// Committed; the `accepted` status event.
    Inserted(JobRecord, JobEvent),
    /// The idempotency key was already used with the same request: that job.
    Existing(JobRecord),
    /// The idempotency key was already used with a different request.
    Conflict(JobRecord),
    /// The queue holds `max_queued` jobs already; nothing was written.
    QueueFull,
}

/// What a heartbeat found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Heartbeat {
    /// The lease is still ours (false: the job was requeued, finished or deleted meanwhile).
    pub owned: bool,
    /// Someone asked to cancel the job.
    pub cancel_requested: bool,
}

/// What a cancel request did.
#[derive(Debug, Clone)]
pub enum CancelOutcome {
    /// The job was queued: it is dismissed now (with its status event).
    Dismissed(JobRecord, JobEvent),
    /// The job is running: the flag is set, the worker stops it.
    Requested(JobRecord),
    /// The job had already finished: its state, unchanged.
    AlreadyFinished(JobRecord),
}

/// How a running job ends.
#[derive(Debug, Clone)]
pub struct Finish {
    pub status: JobStatus,
    pub message: String,
    pub error: Option<JobErrorInfo>,
    /// The result document (successful jobs), stored in the same transaction.
    pub result: Option<serde_json::Value>,
    /// Events stored in the same transaction, before the terminal `status` event (a successful
    /// job's `completed` summary): a job whose result is stored has its `completed` event, and a
    /// job with a `completed` event has its result, whatever fails in between.
    pub events: Vec<(String, serde_json::Value)>,
}

/// A finished job: its record and the events its finish stored, the terminal `status` event last.
#[derive(Debug, Clone)]
pub struct Finished {
    pub job: JobRecord,
    pub events: Vec<JobEvent>,
}

/// Filters of a job listing.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct JobFilter {
    pub status: Option<JobStatus>,
    pub process_id: Option<String>,
    pub run: Option<String>,
    pub created_after_ms: Option<i64>,
    pub created_before_ms: Option<i64>,
    pub limit: usize,
    pub cursor: Option<String>,
}

/// What start-up recovery did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recovery {
    /// Interrupted jobs put back in the queue.
    pub requeued: Vec<String>,
    /// Interrupted jobs over the attempt limit, now failed.
    pub failed: Vec<String>,
}

/// What appending a batch to a run did.
#[derive(Debug, Clone)]
pub enum AppendOutcome {
    /// Appended.
    Appended(RunSummary),
    /// No such run.
    NotFound,
    /// The run is closed.
    Closed,
    /// The batch is invalid (nothing appended).
    Invalid(RunError),
    /// The run would exceed the sample limit (nothing appended).
    TooLarge { samples: u64, limit: u64 },
}

/// What setting a run's vehicle model did.
#[derive(Debug, Clone)]
pub enum ModelOutcome {
    /// Stored (or removed).
    Set(RunSummary),
    /// No such run.
    NotFound,
    /// The model does not fit the run (nothing changed).
    Invalid(RunError),
}

/// The store of jobs and runs.
#[async_trait]
pub trait JobStore: Send + Sync + 'static {
    /// Check the store is reachable.
    async fn ping(&self) -> Result<(), StoreError>;
    /// Close at a clean shutdown, after the last write: SQLite checkpoints its write-ahead log
    /// into the database file (so `sdpgd.db` alone is then a complete copy) and removes it.
    async fn close(&self) -> Result<(), StoreError> {
        Ok(())
    }

    /// Whether other processes use this store at the same time (PostgreSQL). Then start-up
    /// recovery only takes expired leases, never every running job. Default: false.
    fn is_shared(&self) -> bool {
        false
    }

    /// Start relaying into `hub` the events that *other* processes write for jobs watched here,
    /// and waking `queued` (a worker) whenever any process queues or re-queues a job, until
    /// `stop` becomes true. `None` (the default) for a store only this process writes.
    fn relay_events(
        self: std::sync::Arc<Self>,
        hub: crate::events::EventHub,
        queued: std::sync::Arc<tokio::sync::Notify>,
        stop: tokio::sync::watch::Receiver<bool>,
    ) -> Option<tokio::task::JoinHandle<()>> {
        let _ = (hub, queued, stop);
        None
    }

    /// Insert a job (and its idempotency key) atomically, unless the queue already holds
    /// `max_queued` accepted jobs. Committed before this returns.
    async fn insert_job(&self, job: NewJob, max_queued: usize) -> Result<InsertOutcome, StoreError>;
    /// Claim the oldest queued job: running, leased to `owner` for `lease_ms`, attempts + 1.
    async fn claim_next(&self, owner: &str, lease_ms: i64) -> Result<Option<(JobRecord, JobEvent)>, StoreError>;
    /// Extend the lease of a running job owned by `owner`.
    async fn heartbeat(&self, id: &str, owner: &str, lease_ms: i64) -> Result<Heartbeat, StoreError>;
    /// Record progress (0–100) and a message of a running job owned by `owner`.
    async fn set_progress(&self, id: &str, owner: &str, progress: u8, message: &str) -> Result<(), StoreError>;
    /// Append an event (next sequence number of the job). `None` when the job does not exist.
    async fn append_event(&self, id: &str, kind: &str, data: &serde_json::Value) -> Result<Option<JobEvent>, StoreError>;
    /// Finish a running job, only if still leased to `owner` (so a result is stored at most once):
    /// status, result, `finish.events` and the terminal `status` event in one transaction.
    async fn finish(&self, id: &str, owner: &str, finish: &Finish) -> Result<Option<Finished>, StoreError>;
    /// Put a running job owned by `owner` back in the queue (graceful shutdown). The attempt it
    /// gives back is not counted: `attempts` counts the attempts that ran or ended by a fault.
    async fn requeue(&self, id: &str, owner: &str, message: &str) -> Result<Option<(JobRecord, JobEvent)>, StoreError>;
    /// Cancel: dismiss a queued job, flag a running one, leave a finished one.
    async fn request_cancel(&self, id: &str) -> Result<Option<CancelOutcome>, StoreError>;
    /// One job.
    async fn get_job(&self, id: &str) -> Result<Option<JobRecord>, StoreError>;
    /// A job's result document.
    async fn get_result(&self, id: &str) -> Result<Option<serde_json::Value>, StoreError>;
    /// A job's events with sequence numbers above `after`, in order.
    async fn list_events(&self, id: &str, after: u64) -> Result<Vec<JobEvent>, StoreError>;
    /// Jobs, newest first, with filters and limit+1 pagination.
    async fn list_jobs(&self, filter: &JobFilter) -> Result<Page<JobRecord>, StoreError>;
    /// Remove a job with its events and result.
    async fn delete_job(&self, id: &str) -> Result<Option<JobRecord>, StoreError>;
    /// Put interrupted jobs back in the queue: running jobs whose lease has expired, or every
    /// running job when `all_running` (a single-process store at start-up). Jobs that already
    /// used `max_attempts` attempts fail with the reason.
    async fn recover(&self, max_attempts: u32, all_running: bool) -> Result<Recovery, StoreError>;
    /// Remove finished jobs that finished before `before_ms`.
    async fn purge_finished(&self, before_ms: i64) -> Result<u64, StoreError>;
    /// Number of jobs per status.
    async fn counts(&self) -> Result<Vec<(JobStatus, u64)>, StoreError>;

    /// Create a run.
    async fn create_run(&self, id: &str, run: &Run, open: bool) -> Result<RunSummary, StoreError>;
    /// Append a batch to an open run, all or nothing, refusing to exceed `max_samples`.
    async fn append_batch(&self, id: &str, batch: &RunBatch, max_samples: u64) -> Result<AppendOutcome, StoreError>;
    /// Store `model` as the run's vehicle model (`None` removes it), all or nothing; the run
    /// with the model must pass [`Run::validate`].
    async fn set_run_model(&self, id: &str, model: Option<&VehicleModel>) -> Result<ModelOutcome, StoreError>;
    /// Close a run (closing a closed run is a no-op).
    async fn close_run(&self, id: &str) -> Result<Option<RunSummary>, StoreError>;
    /// A run's summary.
    async fn get_run(&self, id: &str) -> Result<Option<RunSummary>, StoreError>;
    /// A run with its data.
    async fn get_run_data(&self, id: &str) -> Result<Option<(RunSummary, Run)>, StoreError>;
    /// A run's frame and geodetic origin, read in the database without loading its streams (a
    /// survey's submission check). Both are fixed when the run is created: batches and models
    /// do not change them.
    async fn get_run_place(&self, id: &str) -> Result<Option<(Frame, Option<GeodeticOrigin>)>, StoreError>;
    /// Runs, newest first, limit+1 pagination.
    async fn list_runs(&self, limit: usize, cursor: Option<&str>) -> Result<Page<RunSummary>, StoreError>;
    /// Delete a run; false when it did not exist.
    async fn delete_run(&self, id: &str) -> Result<bool, StoreError>;
}

/// Names of the streams present in a run.
pub fn stream_names(run: &Run) -> Vec<String> {
    let mut v = Vec::new();
    for (name, s) in [
        ("inputs", &run.inputs),
        ("dvl_velocity", &run.dvl_velocity),
        ("ranges", &run.ranges),
        ("attitude", &run.attitude),
        ("depth", &run.depth),
        ("positions", &run.positions),
    ] {
        if s.is_some() {
            v.push(name.to_string());
        }
    }
    if run.ground_truth.is_some() {
        v.push("ground_truth".into());
    }
    if run.model.is_some() {
        v.push("model".into());
    }
    v
}

/// Encode a keyset cursor `(created_ms, id)`.
pub fn encode_cursor(created_ms: i64, id: &str) -> String {
    format!("{created_ms}.{id}")
}

/// Decode a keyset cursor.
pub fn decode_cursor(cursor: &str) -> Option<(i64, String)> {
    let (a, b) = cursor.split_once('.')?;
    let ms = a.parse().ok()?;
    if b.is_empty() || b.len() > 64 || !b.chars().all(|c| c.is_ascii_alphanumeric() || c == '-') {
        return None;
    }
    Some((ms, b.to_string()))
}
