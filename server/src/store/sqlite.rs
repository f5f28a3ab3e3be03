//! [`JobStore`] on SQLite (sqlx): WAL journal, one file `sdpgd.db` in the data directory,
//! migrations in `server/migrations/sqlite/`.
//!
//! Writes run in `BEGIN IMMEDIATE` transactions (the write lock is taken up front, so two
//! writers never deadlock on a lock upgrade) and are serialised inside the process by a mutex;
//! `busy_timeout` covers other processes.

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

use async_trait::async_trait;
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{SqlSafeStr, SqlitePool, Transaction};

use super::rows::{event_from_row, get_i64, get_str, job_from_row, place_from_row, run_from_row};

use super::*;
use crate::model::{JobView, RunState, now_ms, rfc3339};

/// The embedded store.
pub struct SqliteStore {
    pool: SqlitePool,
    write: tokio::sync::Mutex<()>,
    /// Readiness fails when the database's file system has less free space than this.
    min_free_bytes: u64,
    /// The directory whose free space readiness checks (the data directory, when known).
    dir: Option<std::path::PathBuf>,
}

/// The database file in the data directory.
pub const DB_FILE: &str = "sdpgd.db";
/// The store marker beside it: the store's id, written when the store is created.
pub const MARKER_FILE: &str = "sdpgd.store-id";

/// How a store is checked when it opens and when readiness is asked.
#[derive(Clone, Debug, PartialEq)]
pub struct OpenOptions {
    pub check: crate::config::StoreCheck,
    /// Readiness fails below this much free space where the database lives (0: no check).
    pub min_free_bytes: u64,
    /// Where to measure the free space.
    pub dir: Option<std::path::PathBuf>,
}

impl Default for OpenOptions {
    fn default() -> Self {
        OpenOptions { check: crate::config::StoreCheck::Quick, min_free_bytes: 0, dir: None }
    }
}

/// SQLite's own check of the file: `quick_check` (the b-trees and their pages, O(size), no
/// index cross-checks) or the full `integrity_check`; any answer but `ok` refuses the store.
async fn integrity_check(pool: &SqlitePool, check: crate::config::StoreCheck) -> Result<(), StoreError> {
    use crate::config::StoreCheck;
    let pragma = match check {
        StoreCheck::Off => return Ok(()),
        StoreCheck::Quick => "PRAGMA quick_check(20)",
        StoreCheck::Full => "PRAGMA integrity_check(20)",
    };
    let rows: Vec<String> = sqlx::query_scalar(pragma).fetch_all(pool).await.map_err(|e| match unavailable(e) {
        StoreError::Unavailable(m) => StoreError::Corrupt(format!("the SQLite store could not be checked ({m}); restore sdpgd.db from a backup")),
        other => other,
    })?;
    if rows.len() == 1 && rows[0] == "ok" {
        return Ok(());
    }
    Err(StoreError::Corrupt(format!(
        "the SQLite store is damaged: it failed its integrity check ({pragma}): {}; stop and restore sdpgd.db from a backup",
        rows.join("; ")
    )))
}

fn read_marker(dir: &Path) -> Result<Option<String>, StoreError> {
    match std::fs::read_to_string(dir.join(MARKER_FILE)) {
        Ok(s) => Ok(Some(s.trim().to_string())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(StoreError::Unavailable(format!("cannot read {}: {e}", dir.join(MARKER_FILE).display()))),
    }
}

/// Write the marker durably: a temporary file, fsync, rename over the name.
fn write_marker(dir: &Path, id: &str) -> Result<(), StoreError> {
    use std::io::Write;
    let io = |e: std::io::Error| StoreError::Unavailable(format!("cannot write {}: {e}", dir.join(MARKER_FILE).display()));
    let tmp = dir.join(format!("{MARKER_FILE}.tmp"));
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(format!("{id}\n").as_bytes()).map_err(io)?;
    f.sync_all().map_err(io)?;
    std::fs::rename(&tmp, dir.join(MARKER_FILE)).map_err(io)
}

/// A failed SQLite call as a store error: a damaged file (SQLITE_CORRUPT, SQLITE_NOTADB) is a
/// fault of the store, not a moment's unavailability; everything else (busy, disk full,
/// read-only, I/O) is `Unavailable`.
fn unavailable(e: sqlx::Error) -> StoreError {
    if is_damage(&e) {
        return StoreError::Corrupt(format!("the SQLite store is damaged ({e}); stop the server and restore sdpgd.db from a backup"));
    }
    StoreError::Unavailable(e.to_string())
}

/// SQLITE_CORRUPT (11) or SQLITE_NOTADB (26), in any of their extended codes.
fn is_damage(e: &sqlx::Error) -> bool {
    let sqlx::Error::Database(db) = e else { return false };
    db.code().and_then(|c| c.parse::<i32>().ok()).is_some_and(|c| matches!(c & 0xff, 11 | 26))
}

const JOB_COLUMNS: &str = "id, process_id, status, message, request, request_hash, idempotency_key, runs, created_ms, \
    started_ms, finished_ms, updated_ms, progress, attempts, error, lease_owner, lease_expires_ms, cancel_requested, request_id";

type Tx = Transaction<'static, sqlx::Sqlite>;

impl SqliteStore {
    /// Open (creating if needed) the store in `data_dir/sdpgd.db` with the default checks
    /// ([`OpenOptions::default`]).
    pub async fn open_dir(data_dir: &Path) -> Result<Self, StoreError> {
        Self::open_dir_with(data_dir, &OpenOptions::default()).await
    }

    /// Open (creating if needed) the store in `data_dir/sdpgd.db`, refusing a damaged, emptied
    /// or replaced one: the integrity check of `options.check`, then the directory's store marker
    /// `sdpgd.store-id` against the database's own `store_id` (see [`check_marker`]); then the
    /// migrations.
    pub async fn open_dir_with(data_dir: &Path, options: &OpenOptions) -> Result<Self, StoreError> {
        std::fs::create_dir_all(data_dir)
            .map_err(|e| StoreError::Unavailable(format!("cannot create data directory {}: {e}", data_dir.display())))?;
        let db = data_dir.join(DB_FILE);
        let marker = read_marker(data_dir)?;
        if let Some(id) = &marker {
            let len = std::fs::metadata(&db).map(|m| m.len()).unwrap_or(0);
            if len == 0 {
                return Err(StoreError::Corrupt(format!(
                    "{} is missing or empty, but this data directory held store {id} ({MARKER_FILE}); its jobs and runs would be lost. \
                     Restore {DB_FILE} from a backup, or remove {MARKER_FILE} to start a new, empty store deliberately",
                    db.display()
                )));
            }
        }
        let opts = SqliteConnectOptions::new().filename(&db).create_if_missing(true);
        let options = OpenOptions { dir: Some(data_dir.to_path_buf()), ..options.clone() };
        let store = Self::open(opts, &options).await?;
        store.check_marker(data_dir, marker).await?;
        Ok(store)
    }

    /// Open the store at a `sqlite:` URL (no directory marker: the file is the caller's).
    pub async fn open_url(url: &str) -> Result<Self, StoreError> {
        let opts = SqliteConnectOptions::from_str(url)
            .map_err(|e| StoreError::Unavailable(format!("bad SQLite URL `{url}`: {e}")))?
            .create_if_missing(true);
        Self::open(opts, &OpenOptions::default()).await
    }

    /// The database's identity and the directory's marker must agree: a new store writes both;
    /// a store from before markers (an id-less database, no marker) is given them; a marker
    /// with a database that lacks or has another id is refused (the file was replaced).
    async fn check_marker(&self, data_dir: &Path, marker: Option<String>) -> Result<(), StoreError> {
        let stored: Option<String> =
            sqlx::query_scalar("SELECT value FROM store_meta WHERE key = 'store_id'").fetch_optional(&self.pool).await.map_err(unavailable)?;
        match (marker, stored) {
            (Some(m), Some(s)) if m == s => Ok(()),
            (Some(m), s) => Err(StoreError::Corrupt(format!(
                "{} is not this data directory's store: {MARKER_FILE} names store {m}, the database {}. \
                 Restore the directory's own {DB_FILE} from a backup, or remove {MARKER_FILE} to adopt this database",
                data_dir.join(DB_FILE).display(),
                s.map_or("has no store id (a new, empty database)".to_string(), |s| format!("is store {s}")),
            ))),
            (None, stored) => {
                let id = match stored {
                    Some(s) => s,
                    None => {
                        let id = uuid::Uuid::new_v4().simple().to_string();
                        sqlx::query("INSERT INTO store_meta (key, value) VALUES ('store_id', $1)").bind(&id).execute(&self.pool).await.map_err(unavailable)?;
                        id
                    }
                };
                write_marker(data_dir, &id)
            }
        }
    }

    async fn open(opts: SqliteConnectOptions, options: &OpenOptions) -> Result<Self, StoreError> {
        let opts = opts
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(false);
        let pool = SqlitePoolOptions::new()
            .max_connections(4)
            .acquire_timeout(Duration::from_secs(10))
            .connect_with(opts)
            .await
            .map_err(unavailable)?;
        integrity_check(&pool, options.check).await?;
        migrator()
            .run(&pool)
            .await
            .map_err(|e| StoreError::Unavailable(format!("migrations failed: {e}")))?;
        Ok(SqliteStore { pool, write: tokio::sync::Mutex::new(()), min_free_bytes: options.min_free_bytes, dir: options.dir.clone() })
    }

    async fn write_tx(&self) -> Result<(tokio::sync::MutexGuard<'_, ()>, Tx), StoreError> {
        let guard = self.write.lock().await;
        let tx = self.pool.begin_with("BEGIN IMMEDIATE").await.map_err(unavailable)?;
        Ok((guard, tx))
    }
}

/// The migrations of `server/migrations/sqlite/`, embedded in the binary.
fn migrator() -> sqlx::migrate::Migrator {
    use sqlx::migrate::{Migration, MigrationType};
    let simple = |version, name: &str, sql: &'static str| {
        Migration::new(version, name.to_string().into(), MigrationType::Simple, sqlx::AssertSqlSafe(sql).into_sql_str(), false)
    };
    sqlx::migrate::Migrator::with_migrations(vec![
        simple(1, "init", include_str!("../../migrations/sqlite/0001_init.sql")),
        simple(2, "store_meta", include_str!("../../migrations/sqlite/0002_store_meta.sql")),
    ])
}


async fn job_tx(tx: &mut Tx, id: &str) -> Result<Option<JobRecord>, StoreError> {
    let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1");
    let row = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(id).fetch_optional(&mut **tx).await.map_err(unavailable)?;
    row.as_ref().map(job_from_row).transpose()
}

async fn event_tx(tx: &mut Tx, id: &str, kind: &str, data: &serde_json::Value, now: i64) -> Result<Option<JobEvent>, StoreError> {
    let seq: Option<i64> = sqlx::query_scalar("UPDATE jobs SET last_event_seq = last_event_seq + 1 WHERE id = $1 RETURNING last_event_seq")
        .bind(id)
        .fetch_optional(&mut **tx)
        .await
        .map_err(unavailable)?;
    let Some(seq) = seq else { return Ok(None) };
    sqlx::query("INSERT INTO job_events (job_id, seq, kind, data, time_ms) VALUES ($1, $2, $3, $4, $5)")
        .bind(id)
        .bind(seq)
        .bind(kind)
        .bind(data.to_string())
        .bind(now)
        .execute(&mut **tx)
        .await
        .map_err(unavailable)?;
    Ok(Some(JobEvent { sequence: seq as u64, kind: kind.to_string(), data: data.clone(), time: rfc3339(now) }))
}

/// Append the `status` event of the job's current record.
/// The end of every status change: re-read the changed job, store its `status` event, commit.
/// `what` names the change in the error if the job vanished inside the transaction.
async fn commit_status_change(mut tx: Tx, id: &str, now: i64, what: &str) -> Result<(JobRecord, JobEvent), StoreError> {
    let rec = job_tx(&mut tx, id).await?.ok_or_else(|| StoreError::Corrupt(format!("{what} job missing")))?;
    let ev = status_event_tx(&mut tx, &rec, now).await?;
    tx.commit().await.map_err(unavailable)?;
    Ok((rec, ev))
}

async fn status_event_tx(tx: &mut Tx, job: &JobRecord, now: i64) -> Result<JobEvent, StoreError> {
    let view = serde_json::to_value(JobView::from(job)).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    event_tx(tx, &job.id, "status", &view, now)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("job {} vanished inside its transaction", job.id)))
}

/// Write `run` back as run `id`'s data (samples, streams, `batches` + `batches_added`), re-read
/// its summary and commit: the tail of every change to a stored run.
async fn write_run(mut tx: Tx, id: &str, run: &Run, batches_added: i64) -> Result<RunSummary, StoreError> {
    let data = serde_json::to_string(run).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    let streams = serde_json::to_string(&stream_names(run)).unwrap_or_else(|_| "[]".into());
    sqlx::query("UPDATE runs SET data = $1, samples = $2, batches = batches + $3, streams = $4, updated_ms = $5 WHERE id = $6")
        .bind(data)
        .bind(run.sample_count() as i64)
        .bind(batches_added)
        .bind(streams)
        .bind(now_ms())
        .bind(id)
        .execute(&mut *tx)
        .await
        .map_err(unavailable)?;
    let (summary, _) = run_tx(&mut tx, id).await?.ok_or_else(|| StoreError::Corrupt("run missing".into()))?;
    tx.commit().await.map_err(unavailable)?;
    Ok(summary)
}

async fn run_tx(tx: &mut Tx, id: &str) -> Result<Option<(RunSummary, String)>, StoreError> {
    let row = sqlx::query("SELECT id, name, status, samples, batches, streams, created_ms, updated_ms, data FROM runs WHERE id = $1")
        .bind(id)
        .fetch_optional(&mut **tx)
        .await
        .map_err(unavailable)?;
    match row {
        Some(r) => Ok(Some((run_from_row(&r)?, get_str(&r, "data")?))),
        None => Ok(None),
    }
}

#[async_trait]
impl JobStore for SqliteStore {
    /// Readiness: the store takes a write (a committed probe row: fails when the file is
    /// read-only, damaged or locked beyond the busy timeout) and its file system has at least
    /// `min_free_bytes` free (a full disk often still accepts a small write into the log's
    /// already allocated pages while every larger one fails).
    async fn ping(&self) -> Result<(), StoreError> {
        if let (Some(dir), true) = (&self.dir, self.min_free_bytes > 0) {
            let st = rustix::fs::statvfs(dir).map_err(|e| StoreError::Unavailable(format!("cannot measure free space of {}: {e}", dir.display())))?;
            let free = st.f_bavail.saturating_mul(st.f_frsize);
            if free < self.min_free_bytes {
                return Err(StoreError::Unavailable(format!(
                    "only {free} bytes free in {} (below min_free_bytes = {}); the store cannot take writes reliably",
                    dir.display(),
                    self.min_free_bytes
                )));
            }
        }
        let (_g, mut tx) = self.write_tx().await?;
        sqlx::query("INSERT INTO store_meta (key, value) VALUES ('ready_probe', $1) ON CONFLICT (key) DO UPDATE SET value = excluded.value")
            .bind(now_ms().to_string())
            .execute(&mut *tx)
            .await
            .map_err(unavailable)?;
        tx.commit().await.map_err(unavailable)?;
        Ok(())
    }

    async fn close(&self) -> Result<(), StoreError> {
        sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)").execute(&self.pool).await.map_err(unavailable)?;
        // The last connection to close removes the (now empty) WAL and shared-memory files.
        self.pool.close().await;
        Ok(())
    }

    async fn insert_job(&self, job: NewJob, max_queued: usize) -> Result<InsertOutcome, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        if let Some(key) = &job.idempotency_key {
            let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE idempotency_key = $1");
            let row = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(key).fetch_optional(&mut *tx).await.map_err(unavailable)?;
            if let Some(row) = row {
                let existing = job_from_row(&row)?;
                tx.rollback().await.map_err(unavailable)?;
                return Ok(if existing.request_hash == job.request_hash && existing.process_id == job.process_id {
                    InsertOutcome::Existing(existing)
                } else {
                    InsertOutcome::Conflict(existing)
                });
            }
        }
        let queued: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE status = 'accepted'")
            .fetch_one(&mut *tx)
            .await
            .map_err(unavailable)?;
        if queued as usize >= max_queued {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(InsertOutcome::QueueFull);
        }
        let runs = serde_json::to_string(&job.runs).unwrap_or_else(|_| "[]".into());
        sqlx::query(
            "INSERT INTO jobs (id, process_id, status, message, request, request_hash, idempotency_key, runs, created_ms, updated_ms, request_id) \
             VALUES ($1, $2, 'accepted', 'queued', $3, $4, $5, $6, $7, $7, $8)",
        )
        .bind(&job.id)
        .bind(&job.process_id)
        .bind(job.request.to_string())
        .bind(&job.request_hash)
        .bind(&job.idempotency_key)
        .bind(&runs)
        .bind(job.created_ms)
        .bind(&job.request_id)
        .execute(&mut *tx)
        .await
        .map_err(unavailable)?;
        for r in &job.runs {
            sqlx::query("INSERT INTO job_runs (job_id, run_id) VALUES ($1, $2) ON CONFLICT DO NOTHING")
                .bind(&job.id)
                .bind(r)
                .execute(&mut *tx)
                .await
                .map_err(unavailable)?;
        }
        let (rec, ev) = commit_status_change(tx, &job.id, job.created_ms, "inserted").await?;
        Ok(InsertOutcome::Inserted(rec, ev))
    }

    async fn claim_next(&self, owner: &str, lease_ms: i64) -> Result<Option<(JobRecord, JobEvent)>, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let now = now_ms();
        let id: Option<String> = sqlx::query_scalar(
            "UPDATE jobs SET status = 'running', message = 'running', lease_owner = $1, lease_expires_ms = $2, \
             attempts = attempts + 1, started_ms = $3, updated_ms = $3, progress = 0 \
             WHERE id = (SELECT id FROM jobs WHERE status = 'accepted' ORDER BY created_ms, id LIMIT 1) RETURNING id",
        )
        .bind(owner)
        .bind(now + lease_ms)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await
        .map_err(unavailable)?;
        let Some(id) = id else {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(None);
        };
        let (rec, ev) = commit_status_change(tx, &id, now, "claimed").await?;
        Ok(Some((rec, ev)))
    }

    async fn heartbeat(&self, id: &str, owner: &str, lease_ms: i64) -> Result<Heartbeat, StoreError> {
        let _g = self.write.lock().await;
        let now = now_ms();
        let row: Option<i64> = sqlx::query_scalar(
            "UPDATE jobs SET lease_expires_ms = $1 WHERE id = $2 AND lease_owner = $3 AND status = 'running' RETURNING cancel_requested",
        )
        .bind(now + lease_ms)
        .bind(id)
        .bind(owner)
        .fetch_optional(&self.pool)
        .await
        .map_err(unavailable)?;
        Ok(match row {
            Some(c) => Heartbeat { owned: true, cancel_requested: c != 0 },
            None => Heartbeat { owned: false, cancel_requested: false },
        })
    }

    async fn set_progress(&self, id: &str, owner: &str, progress: u8, message: &str) -> Result<(), StoreError> {
        let _g = self.write.lock().await;
        sqlx::query("UPDATE jobs SET progress = $1, message = $2, updated_ms = $3 WHERE id = $4 AND lease_owner = $5 AND status = 'running'")
            .bind(progress.min(100) as i64)
            .bind(message)
            .bind(now_ms())
            .bind(id)
            .bind(owner)
            .execute(&self.pool)
            .await
            .map_err(unavailable)?;
        Ok(())
    }

    async fn append_event(&self, id: &str, kind: &str, data: &serde_json::Value) -> Result<Option<JobEvent>, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let ev = event_tx(&mut tx, id, kind, data, now_ms()).await?;
        tx.commit().await.map_err(unavailable)?;
        Ok(ev)
    }

    async fn finish(&self, id: &str, owner: &str, finish: &Finish) -> Result<Option<Finished>, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let now = now_ms();
        let error = finish.error.as_ref().map(|e| serde_json::to_string(e).unwrap_or_default());
        let progress: i64 = if finish.status == JobStatus::Successful { 100 } else { -1 };
        let done = sqlx::query(
            "UPDATE jobs SET status = $1, message = $2, error = $3, finished_ms = $4, updated_ms = $4, \
             progress = CASE WHEN $5 >= 0 THEN $5 ELSE progress END, lease_owner = NULL, lease_expires_ms = NULL \
             WHERE id = $6 AND lease_owner = $7 AND status = 'running'",
        )
        .bind(finish.status.as_str())
        .bind(&finish.message)
        .bind(&error)
        .bind(now)
        .bind(progress)
        .bind(id)
        .bind(owner)
        .execute(&mut *tx)
        .await
        .map_err(unavailable)?;
        if done.rows_affected() == 0 {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(None);
        }
        if let Some(result) = &finish.result {
            sqlx::query("INSERT INTO job_results (job_id, result, created_ms) VALUES ($1, $2, $3)")
                .bind(id)
                .bind(result.to_string())
                .bind(now)
                .execute(&mut *tx)
                .await
                .map_err(unavailable)?;
        }
        let mut events = Vec::with_capacity(finish.events.len() + 1);
        for (kind, data) in &finish.events {
            events.extend(event_tx(&mut tx, id, kind, data, now).await?);
        }
        let (job, status) = commit_status_change(tx, id, now, "finished").await?;
        events.push(status);
        Ok(Some(Finished { job, events }))
    }

    async fn requeue(&self, id: &str, owner: &str, message: &str) -> Result<Option<(JobRecord, JobEvent)>, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let now = now_ms();
        let done = sqlx::query(
            "UPDATE jobs SET status = 'accepted', message = $1, updated_ms = $2, progress = 0, lease_owner = NULL, lease_expires_ms = NULL, \
             attempts = MAX(attempts - 1, 0) WHERE id = $3 AND lease_owner = $4 AND status = 'running'",
        )
        .bind(message)
        .bind(now)
        .bind(id)
        .bind(owner)
        .execute(&mut *tx)
        .await
        .map_err(unavailable)?;
        if done.rows_affected() == 0 {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(None);
        }
        let (rec, ev) = commit_status_change(tx, id, now, "requeued").await?;
        Ok(Some((rec, ev)))
    }

    async fn request_cancel(&self, id: &str) -> Result<Option<CancelOutcome>, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let Some(job) = job_tx(&mut tx, id).await? else {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(None);
        };
        let now = now_ms();
        let out = match job.status {
            JobStatus::Accepted => {
                let err = serde_json::to_string(&JobErrorInfo::new("cancelled", "cancelled before it started")).unwrap_or_default();
                sqlx::query(
                    "UPDATE jobs SET status = 'dismissed', message = 'cancelled', error = $1, finished_ms = $2, updated_ms = $2, \
                     cancel_requested = 1 WHERE id = $3",
                )
                .bind(err)
                .bind(now)
                .bind(id)
                .execute(&mut *tx)
                .await
                .map_err(unavailable)?;
                let rec = job_tx(&mut tx, id).await?.ok_or_else(|| StoreError::Corrupt("cancelled job missing".into()))?;
                let ev = status_event_tx(&mut tx, &rec, now).await?;
                CancelOutcome::Dismissed(rec, ev)
            }
            JobStatus::Running => {
                sqlx::query("UPDATE jobs SET cancel_requested = 1, message = 'cancelling', updated_ms = $1 WHERE id = $2")
                    .bind(now)
                    .bind(id)
                    .execute(&mut *tx)
                    .await
                    .map_err(unavailable)?;
                CancelOutcome::Requested(job_tx(&mut tx, id).await?.ok_or_else(|| StoreError::Corrupt("job missing".into()))?)
            }
            _ => CancelOutcome::AlreadyFinished(job),
        };
        tx.commit().await.map_err(unavailable)?;
        Ok(Some(out))
    }

    async fn get_job(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(id).fetch_optional(&self.pool).await.map_err(unavailable)?;
        row.as_ref().map(job_from_row).transpose()
    }

    async fn get_result(&self, id: &str) -> Result<Option<serde_json::Value>, StoreError> {
        let row: Option<String> = sqlx::query_scalar("SELECT result FROM job_results WHERE job_id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(unavailable)?;
        row.map(|s| serde_json::from_str(&s).map_err(|e| StoreError::Corrupt(format!("result: {e}")))).transpose()
    }

    async fn list_events(&self, id: &str, after: u64) -> Result<Vec<JobEvent>, StoreError> {
        let rows = sqlx::query("SELECT seq, kind, data, time_ms FROM job_events WHERE job_id = $1 AND seq > $2 ORDER BY seq")
            .bind(id)
            .bind(after.min(i64::MAX as u64) as i64)
            .fetch_all(&self.pool)
            .await
            .map_err(unavailable)?;
        rows.iter().map(event_from_row).collect()
    }

    async fn list_jobs(&self, f: &JobFilter) -> Result<Page<JobRecord>, StoreError> {
        let mut q = sqlx::QueryBuilder::<sqlx::Sqlite>::new(format!("SELECT {JOB_COLUMNS} FROM jobs WHERE 1 = 1"));
        if let Some(s) = f.status {
            q.push(" AND status = ").push_bind(s.as_str());
        }
        if let Some(p) = &f.process_id {
            q.push(" AND process_id = ").push_bind(p.clone());
        }
        if let Some(r) = &f.run {
            q.push(" AND EXISTS (SELECT 1 FROM job_runs jr WHERE jr.job_id = jobs.id AND jr.run_id = ").push_bind(r.clone()).push(")");
        }
        if let Some(a) = f.created_after_ms {
            q.push(" AND created_ms > ").push_bind(a);
        }
        if let Some(b) = f.created_before_ms {
            q.push(" AND created_ms < ").push_bind(b);
        }
        if let Some(c) = &f.cursor {
            let (ms, id) = decode_cursor(c).ok_or_else(|| StoreError::Corrupt("bad cursor".into()))?;
            q.push(" AND (created_ms < ").push_bind(ms).push(" OR (created_ms = ").push_bind(ms).push(" AND id < ").push_bind(id).push("))");
        }
        q.push(" ORDER BY created_ms DESC, id DESC LIMIT ").push_bind((f.limit + 1) as i64);
        let rows = q.build().fetch_all(&self.pool).await.map_err(unavailable)?;
        let mut items: Vec<JobRecord> = rows.iter().map(job_from_row).collect::<Result<_, _>>()?;
        let next_cursor = if items.len() > f.limit {
            items.truncate(f.limit);
            items.last().map(|j| encode_cursor(j.created_ms, &j.id))
        } else {
            None
        };
        Ok(Page { items, next_cursor })
    }

    async fn delete_job(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let Some(job) = job_tx(&mut tx, id).await? else {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(None);
        };
        for sql in [
            "DELETE FROM job_events WHERE job_id = $1",
            "DELETE FROM job_results WHERE job_id = $1",
            "DELETE FROM job_runs WHERE job_id = $1",
            "DELETE FROM jobs WHERE id = $1",
        ] {
            sqlx::query(sql).bind(id).execute(&mut *tx).await.map_err(unavailable)?;
        }
        tx.commit().await.map_err(unavailable)?;
        Ok(Some(job))
    }

    async fn recover(&self, max_attempts: u32, all_running: bool) -> Result<Recovery, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let now = now_ms();
        let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE status = 'running' AND ($1 = 1 OR lease_expires_ms < $2) ORDER BY created_ms, id");
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(all_running as i64)
            .bind(now)
            .fetch_all(&mut *tx)
            .await
            .map_err(unavailable)?;
        let mut out = Recovery::default();
        for row in &rows {
            let job = job_from_row(row)?;
            if job.cancel_requested {
                let err = serde_json::to_string(&JobErrorInfo::new("cancelled", "cancelled while running; the worker was interrupted"))
                    .unwrap_or_default();
                sqlx::query(
                    "UPDATE jobs SET status = 'dismissed', message = 'cancelled', error = $1, finished_ms = $2, updated_ms = $2, \
                     lease_owner = NULL, lease_expires_ms = NULL WHERE id = $3",
                )
                .bind(err)
                .bind(now)
                .bind(&job.id)
                .execute(&mut *tx)
                .await
                .map_err(unavailable)?;
                out.failed.push(job.id.clone());
            } else if job.attempts >= max_attempts {
                let reason = format!(
                    "interrupted during attempt {} of at most {max_attempts} (worker lost: crash, kill or lease expiry)",
                    job.attempts
                );
                let err = serde_json::to_string(&JobErrorInfo::new("attempts_exhausted", reason.clone())).unwrap_or_default();
                sqlx::query(
                    "UPDATE jobs SET status = 'failed', message = $1, error = $2, finished_ms = $3, updated_ms = $3, \
                     lease_owner = NULL, lease_expires_ms = NULL WHERE id = $4",
                )
                .bind(&reason)
                .bind(err)
                .bind(now)
                .bind(&job.id)
                .execute(&mut *tx)
                .await
                .map_err(unavailable)?;
                out.failed.push(job.id.clone());
            } else {
                let msg = format!("re-queued after an interrupted attempt {}", job.attempts);
                sqlx::query(
                    "UPDATE jobs SET status = 'accepted', message = $1, progress = 0, updated_ms = $2, lease_owner = NULL, \
                     lease_expires_ms = NULL WHERE id = $3",
                )
                .bind(&msg)
                .bind(now)
                .bind(&job.id)
                .execute(&mut *tx)
                .await
                .map_err(unavailable)?;
                out.requeued.push(job.id.clone());
            }
            let rec = job_tx(&mut tx, &job.id).await?.ok_or_else(|| StoreError::Corrupt("recovered job missing".into()))?;
            status_event_tx(&mut tx, &rec, now).await?;
        }
        tx.commit().await.map_err(unavailable)?;
        Ok(out)
    }

    async fn purge_finished(&self, before_ms: i64) -> Result<u64, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let ids: Vec<String> = sqlx::query_scalar(
            "SELECT id FROM jobs WHERE status IN ('successful', 'failed', 'dismissed') AND finished_ms < $1",
        )
        .bind(before_ms)
        .fetch_all(&mut *tx)
        .await
        .map_err(unavailable)?;
        for id in &ids {
            for sql in [
                "DELETE FROM job_events WHERE job_id = $1",
                "DELETE FROM job_results WHERE job_id = $1",
                "DELETE FROM job_runs WHERE job_id = $1",
                "DELETE FROM jobs WHERE id = $1",
            ] {
                sqlx::query(sql).bind(id).execute(&mut *tx).await.map_err(unavailable)?;
            }
        }
        tx.commit().await.map_err(unavailable)?;
        Ok(ids.len() as u64)
    }

    async fn counts(&self) -> Result<Vec<(JobStatus, u64)>, StoreError> {
        let rows = sqlx::query("SELECT status, COUNT(*) AS n FROM jobs GROUP BY status").fetch_all(&self.pool).await.map_err(unavailable)?;
        let mut out: Vec<(JobStatus, u64)> = JobStatus::ALL.iter().map(|s| (*s, 0)).collect();
        for r in &rows {
            let s: JobStatus = get_str(r, "status")?.parse().map_err(StoreError::Corrupt)?;
            let n = get_i64(r, "n")? as u64;
            if let Some(e) = out.iter_mut().find(|(t, _)| *t == s) {
                e.1 = n;
            }
        }
        Ok(out)
    }

    async fn create_run(&self, id: &str, run: &Run, open: bool) -> Result<RunSummary, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let now = now_ms();
        let data = serde_json::to_string(run).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let streams = serde_json::to_string(&stream_names(run)).unwrap_or_else(|_| "[]".into());
        sqlx::query(
            "INSERT INTO runs (id, name, status, samples, batches, streams, data, created_ms, updated_ms) VALUES ($1, $2, $3, $4, 0, $5, $6, $7, $7)",
        )
        .bind(id)
        .bind(&run.name)
        .bind(if open { "open" } else { "closed" })
        .bind(run.sample_count() as i64)
        .bind(streams)
        .bind(data)
        .bind(now)
        .execute(&mut *tx)
        .await
        .map_err(unavailable)?;
        let (summary, _) = run_tx(&mut tx, id).await?.ok_or_else(|| StoreError::Corrupt("created run missing".into()))?;
        tx.commit().await.map_err(unavailable)?;
        Ok(summary)
    }

    async fn append_batch(&self, id: &str, batch: &RunBatch, max_samples: u64) -> Result<AppendOutcome, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let Some((summary, data)) = run_tx(&mut tx, id).await? else {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(AppendOutcome::NotFound);
        };
        if summary.status == RunState::Closed {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(AppendOutcome::Closed);
        }
        let mut run: Run = serde_json::from_str(&data).map_err(|e| StoreError::Corrupt(format!("run data: {e}")))?;
        if let Err(e) = run.append(batch) {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(AppendOutcome::Invalid(e));
        }
        let samples = run.sample_count() as u64;
        if samples > max_samples {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(AppendOutcome::TooLarge { samples, limit: max_samples });
        }
        Ok(AppendOutcome::Appended(write_run(tx, id, &run, 1).await?))
    }

    async fn set_run_model(&self, id: &str, model: Option<&VehicleModel>) -> Result<ModelOutcome, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let Some((_, data)) = run_tx(&mut tx, id).await? else {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(ModelOutcome::NotFound);
        };
        let mut run: Run = serde_json::from_str(&data).map_err(|e| StoreError::Corrupt(format!("run data: {e}")))?;
        run.model = model.cloned();
        if let Err(e) = run.validate_model() {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(ModelOutcome::Invalid(e));
        }
        Ok(ModelOutcome::Set(write_run(tx, id, &run, 0).await?))
    }

    async fn close_run(&self, id: &str) -> Result<Option<RunSummary>, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        sqlx::query("UPDATE runs SET status = 'closed', updated_ms = $1 WHERE id = $2 AND status = 'open'")
            .bind(now_ms())
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(unavailable)?;
        let out = run_tx(&mut tx, id).await?.map(|(s, _)| s);
        tx.commit().await.map_err(unavailable)?;
        Ok(out)
    }

    async fn get_run(&self, id: &str) -> Result<Option<RunSummary>, StoreError> {
        let row = sqlx::query("SELECT id, name, status, samples, batches, streams, created_ms, updated_ms FROM runs WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(unavailable)?;
        row.as_ref().map(run_from_row).transpose()
    }

    async fn get_run_data(&self, id: &str) -> Result<Option<(RunSummary, Run)>, StoreError> {
        let row = sqlx::query("SELECT id, name, status, samples, batches, streams, created_ms, updated_ms, data FROM runs WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(unavailable)?;
        match row {
            Some(r) => {
                let run: Run = serde_json::from_str(&get_str(&r, "data")?).map_err(|e| StoreError::Corrupt(format!("run data: {e}")))?;
                Ok(Some((run_from_row(&r)?, run)))
            }
            None => Ok(None),
        }
    }

    async fn get_run_place(&self, id: &str) -> Result<Option<(Frame, Option<GeodeticOrigin>)>, StoreError> {
        let row = sqlx::query("SELECT data -> '$.frame' AS frame, data -> '$.origin' AS origin FROM runs WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(unavailable)?;
        row.as_ref().map(place_from_row).transpose()
    }

    async fn list_runs(&self, limit: usize, cursor: Option<&str>) -> Result<Page<RunSummary>, StoreError> {
        let mut q = sqlx::QueryBuilder::<sqlx::Sqlite>::new(
            "SELECT id, name, status, samples, batches, streams, created_ms, updated_ms FROM runs WHERE 1 = 1",
        );
        if let Some(c) = cursor {
            let (ms, id) = decode_cursor(c).ok_or_else(|| StoreError::Corrupt("bad cursor".into()))?;
            q.push(" AND (created_ms < ").push_bind(ms).push(" OR (created_ms = ").push_bind(ms).push(" AND id < ").push_bind(id).push("))");
        }
        q.push(" ORDER BY created_ms DESC, id DESC LIMIT ").push_bind((limit + 1) as i64);
        let rows = q.build().fetch_all(&self.pool).await.map_err(unavailable)?;
        let mut items = Vec::new();
        let mut keys = Vec::new();
        for r in &rows {
            items.push(run_from_row(r)?);
            keys.push(get_i64(r, "created_ms")?);
        }
        let next_cursor = if items.len() > limit {
            items.truncate(limit);
            items.last().map(|s| encode_cursor(keys[limit - 1], &s.id))
        } else {
            None
        };
        Ok(Page { items, next_cursor })
    }

    async fn delete_run(&self, id: &str) -> Result<bool, StoreError> {
        let (_g, mut tx) = self.write_tx().await?;
        let n = sqlx::query("DELETE FROM runs WHERE id = $1").bind(id).execute(&mut *tx).await.map_err(unavailable)?.rows_affected();
        tx.commit().await.map_err(unavailable)?;
        Ok(n > 0)
    }
}
