-- sdpgd job store on PostgreSQL, version 1. The same tables and columns as the SQLite schema
-- (server/migrations/sqlite/0001_init.sql): TEXT and BIGINT columns, JSON documents kept as
-- TEXT (the store never queries inside them), times as Unix-epoch milliseconds. Lease times
-- (`lease_expires_ms`) are taken from the database clock, so replicas' clocks need not agree.
-- Applied by sqlx's migrator under its advisory lock, once, however many replicas start at once.

CREATE TABLE jobs (
    id               TEXT PRIMARY KEY,
    process_id       TEXT NOT NULL,
    status           TEXT NOT NULL,
    message          TEXT NOT NULL DEFAULT '',
    request          TEXT NOT NULL,
    request_hash     TEXT NOT NULL,
    idempotency_key  TEXT UNIQUE,
    runs             TEXT NOT NULL DEFAULT '[]',
    created_ms       BIGINT NOT NULL,
    started_ms       BIGINT,
    finished_ms      BIGINT,
    updated_ms       BIGINT NOT NULL,
    progress         BIGINT NOT NULL DEFAULT 0,
    attempts         BIGINT NOT NULL DEFAULT 0,
    error            TEXT,
    lease_owner      TEXT,
    lease_expires_ms BIGINT,
    cancel_requested BIGINT NOT NULL DEFAULT 0,
    request_id       TEXT,
    last_event_seq   BIGINT NOT NULL DEFAULT 0
);

-- The queue (claims scan `status = 'accepted'` oldest first) and listings.
CREATE INDEX jobs_status_created ON jobs (status, created_ms, id);
CREATE INDEX jobs_created ON jobs (created_ms, id);
-- Lease expiry scans touch running jobs only.
CREATE INDEX jobs_running_lease ON jobs (lease_expires_ms) WHERE status = 'running';
-- Retention scans touch finished jobs only.
CREATE INDEX jobs_finished ON jobs (finished_ms) WHERE status IN ('successful', 'failed', 'dismissed');

CREATE TABLE job_runs (
    job_id TEXT NOT NULL,
    run_id TEXT NOT NULL,
    PRIMARY KEY (job_id, run_id)
);

CREATE INDEX job_runs_run ON job_runs (run_id);

CREATE TABLE job_events (
    job_id  TEXT NOT NULL,
    seq     BIGINT NOT NULL,
    kind    TEXT NOT NULL,
    data    TEXT NOT NULL,
    time_ms BIGINT NOT NULL,
    PRIMARY KEY (job_id, seq)
);

CREATE TABLE job_results (
    job_id     TEXT PRIMARY KEY,
    result     TEXT NOT NULL,
    created_ms BIGINT NOT NULL
);

CREATE TABLE runs (
    id         TEXT PRIMARY KEY,
    name       TEXT NOT NULL,
    status     TEXT NOT NULL,
    samples    BIGINT NOT NULL,
    batches    BIGINT NOT NULL,
    streams    TEXT NOT NULL,
    data       TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    updated_ms BIGINT NOT NULL
);

CREATE INDEX runs_created ON runs (created_ms, id);
