-- sdpgd job store, version 2: facts about the store itself.
--   store_id     the store's identity, also written to `sdpgd.store-id` beside the database
--                file, so that an emptied or replaced database is recognised at start-up;
--   ready_probe  the time of the last readiness probe write (readiness proves the store
--                takes writes, not only that it answers).
CREATE TABLE store_meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
