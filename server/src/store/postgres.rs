//! [`JobStore`] on PostgreSQL (sqlx `PgPool`), shared by several replicas of the service:
//! migrations in `server/migrations/postgres/`, selected by `SDPGD_DATABASE_URL=postgres://…`.
//!
//! ## Queue, leases, exactly-once
//!
//! - **Claims** take the oldest queued job with `SELECT … FOR UPDATE SKIP LOCKED` inside the
//!   claiming `UPDATE`, so replicas claiming at the same moment get different jobs and never wait
//!   on each other's row locks.
//! - **Leases**: a running job carries `lease_owner` (replica instance + worker) and
//!   `lease_expires_ms`, set from the *database* clock (`clock_timestamp()`), so replicas' clocks
//!   need not agree. The worker's heartbeat extends it; every replica's maintenance loop calls
//!   [`JobStore::recover`] with `all_running = false`, which re-queues jobs whose lease has
//!   expired (attempts were counted at the claim) or fails them with the reason past
//!   `max_attempts`. Recovery locks the rows it handles with `SKIP LOCKED`, so two replicas never
//!   recover the same job twice. Start-up recovery of a shared store only takes expired leases
//!   ([`JobStore::is_shared`]), never the live jobs of other replicas.
//! - **Exactly once**: `finish`, `requeue`, `heartbeat` and `set_progress` only act while
//!   `lease_owner` is the caller and the job is `running`; a replica that lost its lease (its job
//!   was re-queued and claimed by another) is refused, so a result is stored once.
//! - **Queue bound**: `insert_job` takes a transaction-scoped advisory lock
//!   ([`INSERT_LOCK`]) so that the count of queued jobs and the idempotency-key check are exact
//!   across replicas (inserts are serialised; each holds the lock for a few milliseconds).
//!
//! ## Cross-replica live events: LISTEN/NOTIFY
//!
//! Events are rows of `job_events`. The statement that appends one also calls
//! `pg_notify('sdpgd_job_events', '<origin> <job id> <seq>')` in the same transaction, so the
//! notification is delivered at commit, and only if the event was committed. The payload carries
//! only identifiers (NOTIFY payloads are limited to 8000 bytes; a row result or grid event is far
//! larger), and `<origin>` names the store instance that wrote it. [`PgStore::relay_events`] runs
//! one `PgListener` per replica: for a notification from *another* replica about a job that has
//! live watchers here, it reads the new rows from `job_events` (everything after the last
//! sequence it relayed for that job) and publishes them into the local [`EventHub`]; after a
//! terminal status event it closes the job's channel. A job nobody watches here costs no read
//! (its idle channel, if any, is dropped: [`EventHub::drop_if_unwatched`]). The replica's own
//! events are published by the writer directly, as with SQLite.
//!
//! Why LISTEN/NOTIFY: it needs nothing beside the database the replicas already share (no
//! broker to deploy), it is transactional (no event is announced that was rolled back), and the
//! table stays the one source of truth — a notification is only a wake-up.
//!
//! **Waking idle workers.** A job that becomes `accepted` (inserted, re-queued, recovered) also
//! sends `pg_notify('sdpgd_jobs_queued', '<job id>')` ([`QUEUED_CHANNEL`]) in its transaction;
//! every replica's relay wakes one idle worker on it, so a job submitted to one replica starts at
//! once on another whose workers are idle, not at their next poll (every 500 ms, the fallback;
//! after re-listening the relay also wakes a worker once, for jobs queued in the gap).
//!
//! When the listener's connection drops, notifications sent meanwhile are lost (PostgreSQL does
//! not queue them for a disconnected session). The relay then reconnects with back-off, issues
//! `LISTEN` again, and only after that replays from the table, for every job watched here, the
//! events after the last relayed sequence — so nothing committed in the gap is missed, and
//! anything committed later is notified. Watchers also deduplicate by sequence and resync from
//! the store on any gap (`ops::watch_job`), so a replayed event is never delivered twice.
//!
//! ## Losing the database
//!
//! [`JobStore::ping`] gives up after [`PING_TIMEOUT`], so `/readyz` turns 503 (and gRPC health
//! `NOT_SERVING`) while PostgreSQL is unreachable; other statements fail after the pool's 5 s
//! acquire timeout with [`StoreError::Unavailable`] (503 / UNAVAILABLE). Workers retry their
//! claims every second; a running job's heartbeats fail, so its lease may expire and another
//! replica may take the job over — the worker here then finds its lease lost and stops without
//! storing anything. Its own replica does not take it: the maintenance loop renews the leases
//! held here before it recovers expired ones, and every replica waits one maintenance round
//! after an outage it saw before recovering (`maintain` in `lib.rs`), so a worker still solving
//! or retrying its finish keeps the job. The relay re-listens and replays as above. Nothing
//! needs a restart when the database returns.

use std::collections::HashMap;
use std::str::FromStr;
use std::time::Duration;

use async_trait::async_trait;
use sqlx::postgres::{PgConnectOptions, PgListener, PgPoolOptions, PgRow};
use sqlx::{PgPool, SqlSafeStr, Transaction};

use super::rows::{event_from_row, get_i64, get_str, job_from_row, place_from_row, run_from_row};
use tokio::sync::watch;

use super::*;
use crate::events::EventHub;
use crate::model::{JobView, RunState, now_ms, rfc3339};

/// The NOTIFY channel of job events.
pub const EVENT_CHANNEL: &str = "sdpgd_job_events";
/// The NOTIFY channel that says a job became `accepted` (inserted, re-queued, recovered); the
/// payload is the job id. Idle workers on every replica wake on it.
pub const QUEUED_CHANNEL: &str = "sdpgd_jobs_queued";
/// Key of the transaction-scoped advisory lock that serialises job inserts (queue bound and
/// idempotency keys exact across replicas).
pub const INSERT_LOCK: i64 = 0x5d96_d001;
/// Connections per replica (one of them is held by the event listener).
pub const MAX_CONNECTIONS: u32 = 8;
/// How long a readiness ping may take before the store counts as unreachable.
pub const PING_TIMEOUT: Duration = Duration::from_secs(2);

/// The database clock in Unix-epoch milliseconds (lease times).
const DB_NOW_MS: &str = "(EXTRACT(EPOCH FROM clock_timestamp()) * 1000)::BIGINT";

/// The shared store.
pub struct PgStore {
    pool: PgPool,
    /// Identifies this store instance in NOTIFY payloads (its own events are not relayed back).
    origin: String,
}

fn unavailable(e: sqlx::Error) -> StoreError {
    StoreError::Unavailable(e.to_string())
}

const JOB_COLUMNS: &str = "id, process_id, status, message, request, request_hash, idempotency_key, runs, created_ms, \
    started_ms, finished_ms, updated_ms, progress, attempts, error, lease_owner, lease_expires_ms, cancel_requested, request_id";

type Tx = Transaction<'static, sqlx::Postgres>;

impl PgStore {
    /// Connect to a `postgres://` (or `postgresql://`) URL and run the migrations (under
    /// sqlx's advisory lock, so replicas starting together migrate once).
    pub async fn open(url: &str) -> Result<Self, StoreError> {
        let opts = PgConnectOptions::from_str(url).map_err(|e| StoreError::Unavailable(format!("bad PostgreSQL URL: {e}")))?;
        let pool = PgPoolOptions::new()
            .max_connections(MAX_CONNECTIONS)
            .acquire_timeout(Duration::from_secs(5))
            .connect_with(opts)
            .await
            .map_err(|e| StoreError::Unavailable(format!("cannot connect to PostgreSQL: {e}")))?;
        migrator()
            .run(&pool)
            .await
            .map_err(|e| StoreError::Unavailable(format!("migrations failed: {e}")))?;
        Ok(PgStore { pool, origin: uuid::Uuid::new_v4().simple().to_string() })
    }

    /// The connection pool (tests and tools).
    pub fn pool(&self) -> &PgPool {
        &self.pool
    }

    async fn tx(&self) -> Result<Tx, StoreError> {
        self.pool.begin().await.map_err(unavailable)
    }
}

/// The migrations of `server/migrations/postgres/`, embedded in the binary. sqlx's migrator
/// takes `pg_advisory_lock` (keyed by the database name) before it even creates its
/// `_sqlx_migrations` table, so concurrent start-ups apply each version once.
pub fn migrator() -> sqlx::migrate::Migrator {
    use sqlx::migrate::{Migration, MigrationType};
    let migration = |version, name: &str, sql: &'static str| {
        Migration::new(version, name.to_string().into(), MigrationType::Simple, sqlx::AssertSqlSafe(sql).into_sql_str(), false)
    };
    sqlx::migrate::Migrator::with_migrations(vec![
        migration(1, "init", include_str!("../../migrations/postgres/0001_init.sql")),
        migration(2, "store_meta", include_str!("../../migrations/postgres/0002_store_meta.sql")),
    ])
}


/// A job inside a transaction; `lock` takes its row lock (`FOR UPDATE`) for the decision that follows.
async fn job_tx(tx: &mut Tx, id: &str, lock: bool) -> Result<Option<JobRecord>, StoreError> {
    let sql = format!("SELECT {JOB_COLUMNS} FROM jobs WHERE id = $1{}", if lock { " FOR UPDATE" } else { "" });
    let row = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(id).fetch_optional(&mut **tx).await.map_err(unavailable)?;
    row.as_ref().map(job_from_row).transpose()
}

/// Append an event: next sequence number, the row, and its NOTIFY, in one statement (one round
/// trip, atomic by itself). `None` when the job does not exist.
async fn insert_event<'e, E: sqlx::Executor<'e, Database = sqlx::Postgres>>(
    ex: E,
    origin: &str,
    id: &str,
    kind: &str,
    data: &serde_json::Value,
    now: i64,
) -> Result<Option<JobEvent>, StoreError> {
    let seq: Option<i64> = sqlx::query_scalar(
        "WITH s AS (UPDATE jobs SET last_event_seq = last_event_seq + 1 WHERE id = $1 RETURNING id, last_event_seq), \
         ins AS (INSERT INTO job_events (job_id, seq, kind, data, time_ms) SELECT id, last_event_seq, $2, $3, $4 FROM s RETURNING job_id, seq) \
         SELECT seq FROM ins, LATERAL (SELECT pg_notify('sdpgd_job_events', $5 || ' ' || ins.job_id || ' ' || ins.seq)) AS n",
    )
    .bind(id)
    .bind(kind)
    .bind(data.to_string())
    .bind(now)
    .bind(origin)
    .fetch_optional(ex)
    .await
    .map_err(unavailable)?;
    let Some(seq) = seq else { return Ok(None) };
    Ok(Some(JobEvent { sequence: seq as u64, kind: kind.to_string(), data: data.clone(), time: rfc3339(now) }))
}

/// Append the `status` event of the job's current record.
/// The end of every status change: with the changed job's row, its `status` event and the
/// commit; without one (nothing matched: not the lease owner, not queued), a rollback and `None`.
async fn commit_status_change(mut tx: Tx, row: Option<PgRow>, origin: &str, now: i64) -> Result<Option<(JobRecord, JobEvent)>, StoreError> {
    let Some(row) = row else {
        tx.rollback().await.map_err(unavailable)?;
        return Ok(None);
    };
    let rec = job_from_row(&row)?;
    let ev = status_event_tx(&mut tx, origin, &rec, now).await?;
    tx.commit().await.map_err(unavailable)?;
    Ok(Some((rec, ev)))
}

async fn status_event_tx(tx: &mut Tx, origin: &str, job: &JobRecord, now: i64) -> Result<JobEvent, StoreError> {
    let view = serde_json::to_value(JobView::from(job)).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    if job.status == JobStatus::Accepted {
        // Delivered at commit, to every replica's relay: an idle worker there claims it now
        // rather than at its next poll.
        sqlx::query("SELECT pg_notify($1, $2)").bind(QUEUED_CHANNEL).bind(&job.id).execute(&mut **tx).await.map_err(unavailable)?;
    }
    insert_event(&mut **tx, origin, &job.id, "status", &view, now)
        .await?
        .ok_or_else(|| StoreError::Corrupt(format!("job {} vanished inside its transaction", job.id)))
}

/// Write `run` back as run `id`'s data (samples, streams, `batches` + `batches_added`) and
/// commit, returning its summary: the tail of every change to a stored run (the row is locked
/// by the caller's `run_tx(.., true)`).
async fn write_run(mut tx: Tx, id: &str, run: &Run, batches_added: i64) -> Result<RunSummary, StoreError> {
    let data = serde_json::to_string(run).map_err(|e| StoreError::Corrupt(e.to_string()))?;
    let streams = serde_json::to_string(&stream_names(run)).unwrap_or_else(|_| "[]".into());
    let row = sqlx::query(
        "UPDATE runs SET data = $1, samples = $2, batches = batches + $3, streams = $4, updated_ms = $5 WHERE id = $6 \
         RETURNING id, name, status, samples, batches, streams, created_ms, updated_ms",
    )
    .bind(data)
    .bind(run.sample_count() as i64)
    .bind(batches_added)
    .bind(streams)
    .bind(now_ms())
    .bind(id)
    .fetch_one(&mut *tx)
    .await
    .map_err(unavailable)?;
    let summary = run_from_row(&row)?;
    tx.commit().await.map_err(unavailable)?;
    Ok(summary)
}

async fn run_tx(tx: &mut Tx, id: &str, lock: bool) -> Result<Option<(RunSummary, String)>, StoreError> {
    let sql = format!(
        "SELECT id, name, status, samples, batches, streams, created_ms, updated_ms, data FROM runs WHERE id = $1{}",
        if lock { " FOR UPDATE" } else { "" }
    );
    let row = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(id).fetch_optional(&mut **tx).await.map_err(unavailable)?;
    match row {
        Some(r) => Ok(Some((run_from_row(&r)?, get_str(&r, "data")?))),
        None => Ok(None),
    }
}

/// Parse a NOTIFY payload `<origin> <job id> <seq>`.
fn parse_payload(p: &str) -> Option<(&str, &str, u64)> {
    let mut it = p.split(' ');
    let (origin, job, seq) = (it.next()?, it.next()?, it.next()?.parse().ok()?);
    if it.next().is_some() {
        return None;
    }
    Some((origin, job, seq))
}

impl PgStore {
    /// Publish into `hub` the stored events of `job` after `after`; remember the last one.
    async fn relay_job(&self, hub: &EventHub, last: &mut HashMap<String, u64>, job: &str, after: u64) {
        let events = match self.list_events(job, after).await {
            Ok(e) => e,
            Err(e) => {
                tracing::warn!(error = %e, job_id = job, "event relay: reading events failed (watchers resync from the store)");
                return;
            }
        };
        let mut terminal = false;
        for ev in events {
            last.insert(job.to_string(), ev.sequence);
            terminal |= ev.is_terminal();
            hub.publish(job, ev);
        }
        if terminal {
            hub.close(job);
            last.remove(job);
        }
    }

    /// The relay loop (see the module doc): listen, replay after (re)connecting, relay.
    async fn relay_loop(self: std::sync::Arc<Self>, hub: EventHub, queued: std::sync::Arc<tokio::sync::Notify>, mut stop: watch::Receiver<bool>) {
        let mut last: HashMap<String, u64> = HashMap::new();
        let mut backoff = Duration::from_millis(100);
        loop {
            if *stop.borrow() {
                return;
            }
            let listener = async {
                let mut l = PgListener::connect_with(&self.pool).await?;
                // We reconnect ourselves (with back-off, and a replay after LISTEN).
                l.eager_reconnect(false);
                l.listen_all([EVENT_CHANNEL, QUEUED_CHANNEL]).await?;
                Ok::<_, sqlx::Error>(l)
            };
            let mut listener = match listener.await {
                Ok(l) => l,
                Err(e) => {
                    tracing::warn!(error = %e, "event relay: cannot LISTEN; retrying in {backoff:?}");
                    tokio::select! {
                        _ = tokio::time::sleep(backoff) => {}
                        _ = stop.changed() => return,
                    }
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                    continue;
                }
            };
            backoff = Duration::from_millis(100);
            // A job may have been queued while we were not listening: let a worker look.
            queued.notify_one();
            // LISTEN is active: replay what may have been committed while we were not listening.
            for job in hub.watched_jobs() {
                let after = match last.get(&job) {
                    Some(s) => *s,
                    // Never relayed here: the watchers replayed the store when they subscribed;
                    // the latest event is enough to wake them (a gap makes them resync).
                    None => match self.pool_last_seq(&job).await {
                        Some(s) => s.saturating_sub(1),
                        None => continue,
                    },
                };
                self.relay_job(&hub, &mut last, &job, after).await;
            }
            loop {
                tokio::select! {
                    n = listener.try_recv() => match n {
                        Ok(Some(n)) if n.channel() == QUEUED_CHANNEL => queued.notify_one(),
                        Ok(Some(n)) => {
                            let Some((origin, job, seq)) = parse_payload(n.payload()) else {
                                tracing::warn!(payload = n.payload(), "event relay: unexpected NOTIFY payload");
                                continue;
                            };
                            if origin == self.origin {
                                continue;
                            }
                            if hub.drop_if_unwatched(job) {
                                last.remove(job);
                                continue;
                            }
                            let before = seq.saturating_sub(1);
                            let after = last.get(job).copied().unwrap_or(before).min(before);
                            self.relay_job(&hub, &mut last, job, after).await;
                        }
                        Ok(None) => {
                            tracing::warn!("event relay: the listener connection dropped; re-listening, then replaying from the store");
                            break;
                        }
                        Err(e) => {
                            tracing::warn!(error = %e, "event relay: listener failed; re-listening, then replaying from the store");
                            break;
                        }
                    },
                    _ = stop.changed() => return,
                }
            }
        }
    }

    async fn pool_last_seq(&self, job: &str) -> Option<u64> {
        sqlx::query_scalar::<_, i64>("SELECT last_event_seq FROM jobs WHERE id = $1")
            .bind(job)
            .fetch_optional(&self.pool)
            .await
            .ok()
            .flatten()
            .map(|s| s as u64)
    }
}

#[async_trait]
impl JobStore for PgStore {
    /// Readiness: a committed write of the probe row (fails on a read-only standby, a full disk,
    /// a lost connection), given up after [`PING_TIMEOUT`].
    async fn ping(&self) -> Result<(), StoreError> {
        let probe = sqlx::query(
            "INSERT INTO store_meta (key, value) VALUES ('ready_probe', $1) ON CONFLICT (key) DO UPDATE SET value = excluded.value",
        )
        .bind(format!("{} {}", now_ms(), self.origin))
        .execute(&self.pool);
        match tokio::time::timeout(PING_TIMEOUT, probe).await {
            Ok(r) => r.map(|_| ()).map_err(unavailable),
            Err(_) => Err(StoreError::Unavailable(format!("PostgreSQL did not take the readiness write within {PING_TIMEOUT:?}"))),
        }
    }

    fn is_shared(&self) -> bool {
        true
    }

    fn relay_events(
        self: std::sync::Arc<Self>,
        hub: EventHub,
        queued: std::sync::Arc<tokio::sync::Notify>,
        stop: watch::Receiver<bool>,
    ) -> Option<tokio::task::JoinHandle<()>> {
        Some(tokio::spawn(self.relay_loop(hub, queued, stop)))
    }

    async fn insert_job(&self, job: NewJob, max_queued: usize) -> Result<InsertOutcome, StoreError> {
        let mut tx = self.tx().await?;
        sqlx::query("SELECT pg_advisory_xact_lock($1)").bind(INSERT_LOCK).execute(&mut *tx).await.map_err(unavailable)?;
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
        let sql = format!(
            "INSERT INTO jobs (id, process_id, status, message, request, request_hash, idempotency_key, runs, created_ms, updated_ms, request_id) \
             VALUES ($1, $2, 'accepted', 'queued', $3, $4, $5, $6, $7, $7, $8) RETURNING {JOB_COLUMNS}"
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&job.id)
            .bind(&job.process_id)
            .bind(job.request.to_string())
            .bind(&job.request_hash)
            .bind(&job.idempotency_key)
            .bind(&runs)
            .bind(job.created_ms)
            .bind(&job.request_id)
            .fetch_one(&mut *tx)
            .await
            .map_err(unavailable)?;
        if !job.runs.is_empty() {
            sqlx::query("INSERT INTO job_runs (job_id, run_id) SELECT $1, r FROM UNNEST($2::TEXT[]) AS r ON CONFLICT DO NOTHING")
                .bind(&job.id)
                .bind(&job.runs)
                .execute(&mut *tx)
                .await
                .map_err(unavailable)?;
        }
        let rec = job_from_row(&row)?;
        let ev = status_event_tx(&mut tx, &self.origin, &rec, job.created_ms).await?;
        tx.commit().await.map_err(unavailable)?;
        Ok(InsertOutcome::Inserted(rec, ev))
    }

    async fn claim_next(&self, owner: &str, lease_ms: i64) -> Result<Option<(JobRecord, JobEvent)>, StoreError> {
        let mut tx = self.tx().await?;
        let now = now_ms();
        let sql = format!(
            "UPDATE jobs SET status = 'running', message = 'running', lease_owner = $1, lease_expires_ms = {DB_NOW_MS} + $2, \
             attempts = attempts + 1, started_ms = $3, updated_ms = $3, progress = 0 \
             WHERE id = (SELECT id FROM jobs WHERE status = 'accepted' ORDER BY created_ms, id LIMIT 1 FOR UPDATE SKIP LOCKED) \
             RETURNING {JOB_COLUMNS}"
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(owner)
            .bind(lease_ms)
            .bind(now)
            .fetch_optional(&mut *tx)
            .await
            .map_err(unavailable)?;
        commit_status_change(tx, row, &self.origin, now).await
    }

    async fn heartbeat(&self, id: &str, owner: &str, lease_ms: i64) -> Result<Heartbeat, StoreError> {
        let sql = format!(
            "UPDATE jobs SET lease_expires_ms = {DB_NOW_MS} + $1 WHERE id = $2 AND lease_owner = $3 AND status = 'running' RETURNING cancel_requested"
        );
        let row: Option<i64> = sqlx::query_scalar(sqlx::AssertSqlSafe(sql))
            .bind(lease_ms)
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
        insert_event(&self.pool, &self.origin, id, kind, data, now_ms()).await
    }

    async fn finish(&self, id: &str, owner: &str, finish: &Finish) -> Result<Option<Finished>, StoreError> {
        let mut tx = self.tx().await?;
        let now = now_ms();
        let error = finish.error.as_ref().map(|e| serde_json::to_string(e).unwrap_or_default());
        let progress: i64 = if finish.status == JobStatus::Successful { 100 } else { -1 };
        let sql = format!(
            "UPDATE jobs SET status = $1, message = $2, error = $3, finished_ms = $4, updated_ms = $4, \
             progress = CASE WHEN $5 >= 0 THEN $5 ELSE progress END, lease_owner = NULL, lease_expires_ms = NULL \
             WHERE id = $6 AND lease_owner = $7 AND status = 'running' RETURNING {JOB_COLUMNS}"
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(finish.status.as_str())
            .bind(&finish.message)
            .bind(&error)
            .bind(now)
            .bind(progress)
            .bind(id)
            .bind(owner)
            .fetch_optional(&mut *tx)
            .await
            .map_err(unavailable)?;
        let Some(row) = row else {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(None);
        };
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
            events.extend(insert_event(&mut *tx, &self.origin, id, kind, data, now).await?);
        }
        let Some((job, status)) = commit_status_change(tx, Some(row), &self.origin, now).await? else { return Ok(None) };
        events.push(status);
        Ok(Some(Finished { job, events }))
    }

    async fn requeue(&self, id: &str, owner: &str, message: &str) -> Result<Option<(JobRecord, JobEvent)>, StoreError> {
        let mut tx = self.tx().await?;
        let now = now_ms();
        let sql = format!(
            "UPDATE jobs SET status = 'accepted', message = $1, updated_ms = $2, progress = 0, lease_owner = NULL, lease_expires_ms = NULL, \
             attempts = GREATEST(attempts - 1, 0) WHERE id = $3 AND lease_owner = $4 AND status = 'running' RETURNING {JOB_COLUMNS}"
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(message)
            .bind(now)
            .bind(id)
            .bind(owner)
            .fetch_optional(&mut *tx)
            .await
            .map_err(unavailable)?;
        commit_status_change(tx, row, &self.origin, now).await
    }

    async fn request_cancel(&self, id: &str) -> Result<Option<CancelOutcome>, StoreError> {
        let mut tx = self.tx().await?;
        let Some(job) = job_tx(&mut tx, id, true).await? else {
            tx.rollback().await.map_err(unavailable)?;
            return Ok(None);
        };
        let now = now_ms();
        let out = match job.status {
            JobStatus::Accepted => {
                let err = serde_json::to_string(&JobErrorInfo::new("cancelled", "cancelled before it started")).unwrap_or_default();
                let sql = format!(
                    "UPDATE jobs SET status = 'dismissed', message = 'cancelled', error = $1, finished_ms = $2, updated_ms = $2, \
                     cancel_requested = 1 WHERE id = $3 RETURNING {JOB_COLUMNS}"
                );
                let row = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(err).bind(now).bind(id).fetch_one(&mut *tx).await.map_err(unavailable)?;
                let rec = job_from_row(&row)?;
                let ev = status_event_tx(&mut tx, &self.origin, &rec, now).await?;
                CancelOutcome::Dismissed(rec, ev)
            }
            JobStatus::Running => {
                let sql =
                    format!("UPDATE jobs SET cancel_requested = 1, message = 'cancelling', updated_ms = $1 WHERE id = $2 RETURNING {JOB_COLUMNS}");
                let row = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(now).bind(id).fetch_one(&mut *tx).await.map_err(unavailable)?;
                CancelOutcome::Requested(job_from_row(&row)?)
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
        let mut q = sqlx::QueryBuilder::<sqlx::Postgres>::new(format!("SELECT {JOB_COLUMNS} FROM jobs WHERE 1 = 1"));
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
        let mut tx = self.tx().await?;
        let Some(job) = job_tx(&mut tx, id, true).await? else {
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
        let mut tx = self.tx().await?;
        let now = now_ms();
        let sql = format!(
            "SELECT {JOB_COLUMNS} FROM jobs WHERE status = 'running' AND ($1 OR lease_expires_ms < {DB_NOW_MS}) \
             ORDER BY created_ms, id FOR UPDATE SKIP LOCKED"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql)).bind(all_running).fetch_all(&mut *tx).await.map_err(unavailable)?;
        let mut out = Recovery::default();
        for row in &rows {
            let job = job_from_row(row)?;
            let sql = if job.cancel_requested {
                let err = serde_json::to_string(&JobErrorInfo::new("cancelled", "cancelled while running; the worker was interrupted"))
                    .unwrap_or_default();
                out.failed.push(job.id.clone());
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "UPDATE jobs SET status = 'dismissed', message = 'cancelled', error = $1, finished_ms = $2, updated_ms = $2, \
                     lease_owner = NULL, lease_expires_ms = NULL WHERE id = $3 RETURNING {JOB_COLUMNS}"
                )))
                .bind(err)
                .bind(now)
                .bind(job.id.clone())
            } else if job.attempts >= max_attempts {
                let reason = format!(
                    "interrupted during attempt {} of at most {max_attempts} (worker lost: crash, kill or lease expiry)",
                    job.attempts
                );
                let err = serde_json::to_string(&JobErrorInfo::new("attempts_exhausted", reason.clone())).unwrap_or_default();
                out.failed.push(job.id.clone());
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "UPDATE jobs SET status = 'failed', message = $1, error = $2, finished_ms = $3, updated_ms = $3, \
                     lease_owner = NULL, lease_expires_ms = NULL WHERE id = $4 RETURNING {JOB_COLUMNS}"
                )))
                .bind(reason)
                .bind(err)
                .bind(now)
                .bind(job.id.clone())
            } else {
                let msg = format!("re-queued after an interrupted attempt {}", job.attempts);
                out.requeued.push(job.id.clone());
                sqlx::query(sqlx::AssertSqlSafe(format!(
                    "UPDATE jobs SET status = 'accepted', message = $1, progress = 0, updated_ms = $2, lease_owner = NULL, \
                     lease_expires_ms = NULL WHERE id = $3 RETURNING {JOB_COLUMNS}"
                )))
                .bind(msg)
                .bind(now)
                .bind(job.id.clone())
            };
            let row = sql.fetch_one(&mut *tx).await.map_err(unavailable)?;
            let rec = job_from_row(&row)?;
            status_event_tx(&mut tx, &self.origin, &rec, now).await?;
        }
        tx.commit().await.map_err(unavailable)?;
        Ok(out)
    }

    async fn purge_finished(&self, before_ms: i64) -> Result<u64, StoreError> {
        let n: i64 = sqlx::query_scalar(
            "WITH gone AS (DELETE FROM jobs WHERE status IN ('successful', 'failed', 'dismissed') AND finished_ms < $1 RETURNING id), \
             e AS (DELETE FROM job_events WHERE job_id IN (SELECT id FROM gone)), \
             r AS (DELETE FROM job_results WHERE job_id IN (SELECT id FROM gone)), \
             jr AS (DELETE FROM job_runs WHERE job_id IN (SELECT id FROM gone)) \
             SELECT COUNT(*) FROM gone",
        )
        .bind(before_ms)
        .fetch_one(&self.pool)
        .await
        .map_err(unavailable)?;
        Ok(n as u64)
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
        let now = now_ms();
        let data = serde_json::to_string(run).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let streams = serde_json::to_string(&stream_names(run)).unwrap_or_else(|_| "[]".into());
        let row = sqlx::query(
            "INSERT INTO runs (id, name, status, samples, batches, streams, data, created_ms, updated_ms) VALUES ($1, $2, $3, $4, 0, $5, $6, $7, $7) \
             RETURNING id, name, status, samples, batches, streams, created_ms, updated_ms",
        )
        .bind(id)
        .bind(&run.name)
        .bind(if open { "open" } else { "closed" })
        .bind(run.sample_count() as i64)
        .bind(streams)
        .bind(data)
        .bind(now)
        .fetch_one(&self.pool)
        .await
        .map_err(unavailable)?;
        run_from_row(&row)
    }

    async fn append_batch(&self, id: &str, batch: &RunBatch, max_samples: u64) -> Result<AppendOutcome, StoreError> {
        let mut tx = self.tx().await?;
        // The row lock serialises appends to one run across replicas.
        let Some((summary, data)) = run_tx(&mut tx, id, true).await? else {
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
        let mut tx = self.tx().await?;
        // The row lock serialises this with appends to the run across replicas.
        let Some((_, data)) = run_tx(&mut tx, id, true).await? else {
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
        let mut tx = self.tx().await?;
        sqlx::query("UPDATE runs SET status = 'closed', updated_ms = $1 WHERE id = $2 AND status = 'open'")
            .bind(now_ms())
            .bind(id)
            .execute(&mut *tx)
            .await
            .map_err(unavailable)?;
        let out = run_tx(&mut tx, id, false).await?.map(|(s, _)| s);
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
        let row = sqlx::query("SELECT (data::jsonb -> 'frame')::text AS frame, (data::jsonb -> 'origin')::text AS origin FROM runs WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await
            .map_err(unavailable)?;
        row.as_ref().map(place_from_row).transpose()
    }

    async fn list_runs(&self, limit: usize, cursor: Option<&str>) -> Result<Page<RunSummary>, StoreError> {
        let mut q = sqlx::QueryBuilder::<sqlx::Postgres>::new(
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
        let n = sqlx::query("DELETE FROM runs WHERE id = $1").bind(id).execute(&self.pool).await.map_err(unavailable)?.rows_affected();
        Ok(n > 0)
    }
}

#[cfg(test)]
mod tests {
    use super::parse_payload;

    #[test]
    fn notify_payloads_parse_strictly() {
        assert_eq!(parse_payload("abc 0190-x 7"), Some(("abc", "0190-x", 7)));
        assert_eq!(parse_payload("abc 0190-x"), None);
        assert_eq!(parse_payload("abc 0190-x seven"), None);
        assert_eq!(parse_payload("abc 0190-x 7 8"), None);
    }
}
