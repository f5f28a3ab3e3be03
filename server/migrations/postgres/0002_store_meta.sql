-- sdpgd job store (PostgreSQL), version 2: facts about the store itself.
--   ready_probe  the time of the last readiness probe write and the replica that made it
--                (readiness proves the database takes writes — not a read-only standby after a
--                failover, not a full disk — not only that it answers).
CREATE TABLE store_meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
