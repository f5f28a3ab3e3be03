//! The PostgreSQL job store and several replicas on one database, against the real PostgreSQL
//! (127.0.0.1:5432, database `test`; `SDPGD_TEST_POSTGRES_URL` overrides). Every test creates
//! its own database `sdpgd_t_<uuid>` and drops it at the end, so the tests run in parallel.
//! Without PostgreSQL each test prints `SKIPPED …` and returns, unless
//! `SDPGD_REQUIRE_POSTGRES=1` (CI), which turns that into a failure.

mod common;
mod pgsupport;

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use pgsupport::*;
use sdpgd_server::events::EventHub;
use sdpgd_server::model::{JobEvent, JobStatus, NewJob, now_ms};
use sdpgd_server::runs::{Run, RunBatch};
use sdpgd_server::store::postgres::PgStore;
use sdpgd_server::store::sqlite::SqliteStore;
use sdpgd_server::store::{AppendOutcome, CancelOutcome, Finish, InsertOutcome, JobFilter, JobStore, ModelOutcome};
use serde_json::{Value, json};
use tonic_health::pb::health_check_response::ServingStatus;

fn new_job(id: &str, created_ms: i64, key: Option<&str>, hash: &str) -> NewJob {
    NewJob {
        id: id.into(),
        process_id: "smoother".into(),
        request: json!({"inputs": {"n": id}}),
        request_hash: hash.into(),
        idempotency_key: key.map(str::to_string),
        runs: vec![],
        created_ms,
        request_id: Some(format!("req-{id}")),
    }
}

fn fin(status: JobStatus, result: Option<Value>) -> Finish {
    Finish { status, message: status.as_str().into(), error: None, result, events: vec![] }
}

fn run_json(name: &str, t: &[f64]) -> Run {
    serde_json::from_value(json!({"name": name, "depth": {"columns": ["depth"], "t": t, "values": t.iter().map(|x| [x * 2.0]).collect::<Vec<_>>()}}))
        .expect("run")
}

fn batch_json(t: &[f64]) -> RunBatch {
    serde_json::from_value(json!({"depth": {"columns": ["depth"], "t": t, "values": t.iter().map(|x| [x * 2.0]).collect::<Vec<_>>()}})).expect("batch")
}

/// The store contract: the same cases run on SQLite and on PostgreSQL.
async fn contract(store: Arc<dyn JobStore>) {
    let t0 = now_ms() - 1_000_000;
    store.ping().await.unwrap();

    // Insert, idempotency.
    let InsertOutcome::Inserted(a, ev) = store.insert_job(new_job("a", t0, Some("ka"), "h1"), 100).await.unwrap() else { panic!("insert a") };
    assert_eq!((a.status, a.attempts, ev.sequence, ev.kind.as_str()), (JobStatus::Accepted, 0, 1, "status"));
    assert_eq!(ev.data["status"], "accepted");
    assert_eq!(a.request_id.as_deref(), Some("req-a"));
    assert!(matches!(store.insert_job(new_job("a2", t0 + 1, Some("ka"), "h1"), 100).await.unwrap(), InsertOutcome::Existing(j) if j.id == "a"));
    assert!(matches!(store.insert_job(new_job("a3", t0 + 1, Some("ka"), "other"), 100).await.unwrap(), InsertOutcome::Conflict(j) if j.id == "a"));
    assert!(store.get_job("a2").await.unwrap().is_none());
    for (i, id) in ["b", "c", "d"].iter().enumerate() {
        assert!(matches!(store.insert_job(new_job(id, t0 + 10 + i as i64, None, "h"), 100).await.unwrap(), InsertOutcome::Inserted(..)));
    }
    // The queue bound counts queued jobs only, and refuses without writing.
    assert!(matches!(store.insert_job(new_job("full", t0 + 20, None, "h"), 4).await.unwrap(), InsertOutcome::QueueFull));
    assert!(store.get_job("full").await.unwrap().is_none());

    // Claims: oldest first, attempts counted, lease set.
    let (ja, ev) = store.claim_next("w1", 60_000).await.unwrap().unwrap();
    assert_eq!((ja.id.as_str(), ja.status, ja.attempts, ja.lease_owner.as_deref()), ("a", JobStatus::Running, 1, Some("w1")));
    assert!(ja.lease_expires_ms.unwrap() > now_ms() + 50_000);
    assert_eq!((ev.sequence, ev.data["status"].as_str()), (2, Some("running")));
    // Heartbeat, progress: the owner only.
    assert_eq!(store.heartbeat("a", "w1", 60_000).await.unwrap().owned, true);
    assert_eq!(store.heartbeat("a", "intruder", 60_000).await.unwrap().owned, false);
    store.set_progress("a", "w1", 40, "half").await.unwrap();
    store.set_progress("a", "intruder", 90, "no").await.unwrap();
    let j = store.get_job("a").await.unwrap().unwrap();
    assert_eq!((j.progress, j.message.as_str()), (40, "half"));
    // Events: next sequence, none for a missing job.
    let e3 = store.append_event("a", "progress", &json!({"iteration": 3})).await.unwrap().unwrap();
    assert_eq!((e3.sequence, e3.kind.as_str()), (3, "progress"));
    assert!(store.append_event("missing", "progress", &json!({})).await.unwrap().is_none());
    // Cancel of a running job sets the flag, the heartbeat reports it.
    assert!(matches!(store.request_cancel("a").await.unwrap(), Some(CancelOutcome::Requested(j)) if j.cancel_requested));
    assert_eq!(store.heartbeat("a", "w1", 60_000).await.unwrap().cancel_requested, true);
    // Finish: the owner only, once; the result with it.
    assert!(store.finish("a", "intruder", &fin(JobStatus::Successful, Some(json!({"x": 0})))).await.unwrap().is_none());
    assert!(store.requeue("a", "intruder", "no").await.unwrap().is_none());
    // The `completed` summary, the result and the terminal status land in one transaction.
    let with_summary = Finish { events: vec![("completed".into(), json!({"status": "successful"}))], ..fin(JobStatus::Successful, Some(json!({"x": 1}))) };
    let done = store.finish("a", "w1", &with_summary).await.unwrap().unwrap();
    let fa = &done.job;
    assert_eq!((fa.status, fa.progress, fa.lease_owner.clone()), (JobStatus::Successful, 100, None));
    let kinds: Vec<&str> = done.events.iter().map(|e| e.kind.as_str()).collect();
    assert_eq!(kinds, ["completed", "status"]);
    assert_eq!(done.events[1].sequence, done.events[0].sequence + 1);
    let fev = done.events.last().unwrap();
    assert!(fev.is_terminal());
    assert!(store.finish("a", "w1", &fin(JobStatus::Successful, Some(json!({"x": 2})))).await.unwrap().is_none(), "a result is stored once");
    assert_eq!(store.get_result("a").await.unwrap(), Some(json!({"x": 1})));
    assert!(store.heartbeat("a", "w1", 60_000).await.unwrap() == sdpgd_server::store::Heartbeat { owned: false, cancel_requested: false });
    let evs = store.list_events("a", 0).await.unwrap();
    assert_eq!(evs.iter().map(|e| e.sequence).collect::<Vec<_>>(), vec![1, 2, 3, 4, 5]);
    assert_eq!(store.list_events("a", 2).await.unwrap().iter().map(|e| e.sequence).collect::<Vec<_>>(), vec![3, 4, 5]);
    assert!(matches!(store.request_cancel("a").await.unwrap(), Some(CancelOutcome::AlreadyFinished(j)) if j.status == JobStatus::Successful));
    assert!(store.request_cancel("missing").await.unwrap().is_none());

    // Requeue by the owner (graceful shutdown) puts it back and gives its attempt back (a
    // shutdown is not a fault): the next claim is attempt 1 again.
    let (jb, _) = store.claim_next("w1", 60_000).await.unwrap().unwrap();
    assert_eq!(jb.id, "b");
    let (rb, rev) = store.requeue("b", "w1", "re-queued at shutdown").await.unwrap().unwrap();
    assert_eq!((rb.status, rb.message.as_str(), rev.data["status"].as_str()), (JobStatus::Accepted, "re-queued at shutdown", Some("accepted")));
    let (jb, _) = store.claim_next("w2", 60_000).await.unwrap().unwrap();
    assert_eq!((jb.id.as_str(), jb.attempts), ("b", 1));

    // Cancel of a queued job dismisses it at once.
    assert!(matches!(store.request_cancel("d").await.unwrap(), Some(CancelOutcome::Dismissed(j, e)) if j.status == JobStatus::Dismissed && e.is_terminal()));

    // Lease expiry: a live lease is left alone by the periodic recovery; an expired one is
    // re-queued (under the attempt limit) or failed with the reason (at it).
    let (jc, _) = store.claim_next("dead", 1).await.unwrap().unwrap();
    assert_eq!(jc.id, "c");
    tokio::time::sleep(Duration::from_millis(30)).await;
    let r = store.recover(3, false).await.unwrap();
    assert_eq!((r.requeued.clone(), r.failed.clone()), (vec!["c".to_string()], vec![]), "b's lease is live, c's expired");
    let c = store.get_job("c").await.unwrap().unwrap();
    assert_eq!((c.status, c.attempts, c.lease_owner.clone()), (JobStatus::Accepted, 1, None));
    assert!(store.heartbeat("c", "dead", 60_000).await.unwrap().owned == false, "the old owner lost it");
    assert!(store.finish("c", "dead", &fin(JobStatus::Successful, Some(json!({})))).await.unwrap().is_none(), "a lost lease cannot finish");
    let (jc, _) = store.claim_next("dead2", 1).await.unwrap().unwrap();
    assert_eq!((jc.id.as_str(), jc.attempts), ("c", 2));
    tokio::time::sleep(Duration::from_millis(30)).await;
    let r = store.recover(2, false).await.unwrap();
    assert_eq!(r.failed, vec!["c".to_string()]);
    let c = store.get_job("c").await.unwrap().unwrap();
    assert_eq!(c.status, JobStatus::Failed);
    let err = c.error.unwrap();
    assert_eq!(err.code, "attempts_exhausted");
    assert!(err.message.contains("attempt 2 of at most 2"), "{}", err.message);
    let statuses: Vec<String> =
        store.list_events("c", 0).await.unwrap().iter().map(|e| e.data["status"].as_str().unwrap_or("").to_string()).collect();
    assert_eq!(statuses, ["accepted", "running", "accepted", "running", "failed"]);
    // A cancelled job whose worker died ends dismissed.
    store.request_cancel("b").await.unwrap();
    let r = store.recover(5, true).await.unwrap();
    assert_eq!(r.failed, vec!["b".to_string()]);
    assert_eq!(store.get_job("b").await.unwrap().unwrap().status, JobStatus::Dismissed);

    // Listing: newest first, filters, limit+1 pagination.
    let page = store.list_jobs(&JobFilter { limit: 2, ..Default::default() }).await.unwrap();
    assert_eq!(page.items.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(), ["d", "c"]);
    let next = store.list_jobs(&JobFilter { limit: 2, cursor: page.next_cursor.clone(), ..Default::default() }).await.unwrap();
    assert_eq!(next.items.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(), ["b", "a"]);
    assert!(next.next_cursor.is_none());
    let failed = store.list_jobs(&JobFilter { limit: 10, status: Some(JobStatus::Failed), ..Default::default() }).await.unwrap();
    assert_eq!(failed.items.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(), ["c"]);
    let after = store.list_jobs(&JobFilter { limit: 10, created_after_ms: Some(t0 + 10), ..Default::default() }).await.unwrap();
    assert_eq!(after.items.len(), 2);
    let counts = store.counts().await.unwrap();
    let count = |s: JobStatus| counts.iter().find(|(t, _)| *t == s).map(|(_, n)| *n).unwrap();
    assert_eq!((count(JobStatus::Successful), count(JobStatus::Failed), count(JobStatus::Dismissed)), (1, 1, 2));

    // Delete removes the events and the result; purge removes finished jobs before a time.
    assert_eq!(store.delete_job("a").await.unwrap().map(|j| j.id), Some("a".into()));
    assert!(store.get_job("a").await.unwrap().is_none());
    assert!(store.get_result("a").await.unwrap().is_none());
    assert!(store.list_events("a", 0).await.unwrap().is_empty());
    assert!(store.delete_job("a").await.unwrap().is_none());
    assert_eq!(store.purge_finished(now_ms() + 1000).await.unwrap(), 3);
    assert!(store.list_jobs(&JobFilter { limit: 10, ..Default::default() }).await.unwrap().items.is_empty());

    // Runs: create, append all-or-nothing with the sample limit, close, list, delete.
    let open = store.create_run("r1", &run_json("one", &[0.0, 1.0]), true).await.unwrap();
    assert_eq!((open.samples, open.batches, open.streams.clone()), (2, 0, vec!["depth".to_string()]));
    let AppendOutcome::Appended(s) = store.append_batch("r1", &batch_json(&[2.0, 3.0]), 100).await.unwrap() else { panic!("append") };
    assert_eq!((s.samples, s.batches), (4, 1));
    assert!(matches!(store.append_batch("r1", &batch_json(&[1.5]), 100).await.unwrap(), AppendOutcome::Invalid(_)));
    assert!(matches!(store.append_batch("r1", &batch_json(&[4.0, 5.0]), 5).await.unwrap(), AppendOutcome::TooLarge { samples: 6, limit: 5 }));
    assert!(matches!(store.append_batch("nope", &batch_json(&[4.0]), 100).await.unwrap(), AppendOutcome::NotFound));
    let closed = store.close_run("r1").await.unwrap().unwrap();
    assert_eq!(closed.status, sdpgd_server::model::RunState::Closed);
    assert!(store.close_run("r1").await.unwrap().is_some(), "closing twice is a no-op");
    assert!(matches!(store.append_batch("r1", &batch_json(&[9.0]), 100).await.unwrap(), AppendOutcome::Closed));
    let (_, data) = store.get_run_data("r1").await.unwrap().unwrap();
    assert_eq!(data.depth.unwrap().t, vec![0.0, 1.0, 2.0, 3.0]);
    // The vehicle model: stored all or nothing (also on a closed run), then removed.
    let model = sdpgd_server::runs::VehicleModel {
        states: vec!["x".into(), "vx".into()],
        inputs: vec![],
        dt: 0.5,
        A: vec![vec![1.0, 0.5], vec![0.0, 0.8]],
        B: vec![vec![], vec![]],
        source: Some("given".into()),
        velocity_frame: Default::default(),
    };
    let ModelOutcome::Set(s) = store.set_run_model("r1", Some(&model)).await.unwrap() else { panic!("set model") };
    assert!(s.streams.contains(&"model".to_string()));
    assert_eq!(store.get_run_data("r1").await.unwrap().unwrap().1.model.as_ref(), Some(&model));
    let bad = sdpgd_server::runs::VehicleModel { A: vec![vec![1.0]], ..model.clone() };
    assert!(matches!(store.set_run_model("r1", Some(&bad)).await.unwrap(), ModelOutcome::Invalid(e) if e.field == "model.A"));
    assert_eq!(store.get_run_data("r1").await.unwrap().unwrap().1.model.as_ref(), Some(&model), "a bad model changes nothing");
    assert!(matches!(store.set_run_model("nope", Some(&model)).await.unwrap(), ModelOutcome::NotFound));
    let ModelOutcome::Set(s) = store.set_run_model("r1", None).await.unwrap() else { panic!("remove model") };
    assert!(!s.streams.contains(&"model".to_string()));
    assert_eq!(store.get_run_data("r1").await.unwrap().unwrap().1.model, None);
    tokio::time::sleep(Duration::from_millis(3)).await;
    store.create_run("r2", &run_json("two", &[0.0]), false).await.unwrap();
    let runs = store.list_runs(1, None).await.unwrap();
    assert_eq!(runs.items[0].id, "r2");
    let runs = store.list_runs(1, runs.next_cursor.as_deref()).await.unwrap();
    assert_eq!((runs.items[0].id.as_str(), runs.next_cursor.clone()), ("r1", None));
    assert!(store.create_run("r2", &run_json("again", &[0.0]), false).await.is_err(), "run ids are unique");
    assert!(store.delete_run("r2").await.unwrap());
    assert!(!store.delete_run("r2").await.unwrap());
    assert!(store.get_run("r2").await.unwrap().is_none());
    // A run's frame and origin, read without its streams (the survey's submission check).
    use sdpgd_server::runs::{Frame, GeodeticOrigin};
    assert_eq!(store.get_run_place("r1").await.unwrap(), Some((Frame::Ned, None)));
    let origin = GeodeticOrigin { latitude: 50.123456789, longitude: -8.5 };
    store.create_run("r3", &Run { frame: Frame::Enu, origin: Some(origin), ..run_json("three", &[0.0]) }, false).await.unwrap();
    assert_eq!(store.get_run_place("r3").await.unwrap(), Some((Frame::Enu, Some(origin))));
    assert_eq!(store.get_run_place("nope").await.unwrap(), None);
    assert!(store.delete_run("r3").await.unwrap());

    // Runs of a job are recorded (listing by run).
    let mut with_run = new_job("jr", now_ms(), None, "h");
    with_run.runs = vec!["r1".into()];
    store.insert_job(with_run, 100).await.unwrap();
    let by_run = store.list_jobs(&JobFilter { limit: 10, run: Some("r1".into()), ..Default::default() }).await.unwrap();
    assert_eq!(by_run.items.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(), ["jr"]);
    assert_eq!(by_run.items[0].runs, vec!["r1".to_string()]);
    store.delete_job("jr").await.unwrap();

    // Concurrent claimers: every job is claimed exactly once.
    let n = 40;
    for i in 0..n {
        store.insert_job(new_job(&format!("q{i:02}"), now_ms() + i, None, "h"), 1000).await.unwrap();
    }
    let mut tasks = Vec::new();
    for w in 0..6 {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            let mut got = Vec::new();
            while let Some((j, _)) = store.claim_next(&format!("c{w}"), 60_000).await.unwrap() {
                got.push(j.id);
            }
            got
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    let unique: HashSet<_> = all.iter().collect();
    assert_eq!((all.len(), unique.len()), (n as usize, n as usize), "each job claimed once: {all:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn store_contract_on_postgres() {
    let Some(db) = fresh_db("store_contract_on_postgres").await else { return };
    let store = Arc::new(PgStore::open(&db.url).await.expect("open"));
    assert!(store.is_shared());
    contract(store).await;
}

/// The same contract on the embedded store: the two implementations agree.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn store_contract_on_sqlite() {
    let dir = tempfile::tempdir().unwrap();
    let store = Arc::new(SqliteStore::open_dir(dir.path()).await.unwrap());
    assert!(!store.is_shared());
    contract(store).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_postgres_urls_are_refused_clearly() {
    let Some(_db) = fresh_db("bad_postgres_urls_are_refused_clearly").await else { return };
    let e = PgStore::open("postgres://postgres@127.0.0.1:5432/sdpgd_no_such_database").await.err().expect("refused");
    assert!(e.to_string().contains("cannot connect to PostgreSQL"), "{e}");
    let e = PgStore::open("postgres://postgres@127.0.0.1:notaport/x").await.err().expect("refused");
    assert!(e.to_string().contains("bad PostgreSQL URL"), "{e}");
}

/// Concurrent start-ups migrate once: sqlx's migrator waits for its advisory lock (held here by
/// the test, so the four openers provably queue behind it), then exactly one applies each version.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn concurrent_startups_migrate_once_under_the_advisory_lock() {
    let Some(db) = fresh_db("concurrent_startups_migrate_once_under_the_advisory_lock").await else { return };
    use sqlx::Connection;
    let mut holder = sqlx::postgres::PgConnection::connect(&db.url).await.unwrap();
    // sqlx's key: 0x3d32ad9e * CRC-32 (IEEE) of the database name.
    let key: i64 = 0x3d32ad9e * (crc32fast::hash(db.name.as_bytes()) as i64);
    sqlx::query("SELECT pg_advisory_lock($1)").bind(key).execute(&mut holder).await.unwrap();
    let openers: Vec<_> = (0..4)
        .map(|_| {
            let url = db.url.clone();
            tokio::spawn(async move { PgStore::open(&url).await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert!(openers.iter().all(|h| !h.is_finished()), "the openers wait for the migration lock");
    let waiting: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM pg_locks WHERE locktype = 'advisory' AND NOT granted")
        .fetch_one(&mut holder)
        .await
        .unwrap();
    assert!(waiting >= 1, "someone waits on the advisory lock");
    let table: Option<String> = sqlx::query_scalar("SELECT to_regclass('_sqlx_migrations')::TEXT").fetch_one(&mut holder).await.unwrap();
    assert_eq!(table, None, "nothing is created before the lock is taken");
    sqlx::query("SELECT pg_advisory_unlock($1)").bind(key).execute(&mut holder).await.unwrap();
    for h in openers {
        let store = h.await.unwrap().expect("every replica starts");
        store.ping().await.unwrap();
    }
    let rows: Vec<(i64, bool)> = sqlx::query_as("SELECT version, success FROM _sqlx_migrations ORDER BY version").fetch_all(&mut holder).await.unwrap();
    assert_eq!(rows, vec![(1, true), (2, true)], "each version applied once");
    // And without the test holding the lock: four more at once on the migrated database.
    let again = futures::future::join_all((0..4).map(|_| PgStore::open(&db.url))).await;
    assert!(again.iter().all(|r| r.is_ok()));
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM _sqlx_migrations").fetch_one(&mut holder).await.unwrap();
    assert_eq!(n, 2);
    let _ = holder.close().await;
}

/// Readiness is a write: a database that still answers `SELECT 1` but refuses writes (a
/// read-only standby after a failover, here `default_transaction_read_only`) is not ready; it is
/// ready again once it takes writes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_database_that_refuses_writes_is_not_ready() {
    let Some(db) = fresh_db("a_database_that_refuses_writes_is_not_ready").await else { return };
    use sqlx::Connection;
    let store = PgStore::open(&db.url).await.unwrap();
    store.ping().await.expect("ready on a writable database");
    let mut admin = sqlx::postgres::PgConnection::connect(&db.url).await.unwrap();
    // Connections opened from now on are read-only; end the store's current ones so that it
    // reconnects into the new setting (as after a failover).
    let read_only = |on: bool| format!("ALTER DATABASE {} SET default_transaction_read_only = {}", db.name, if on { "on" } else { "off" });
    let reconnect = "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = current_database() AND pid <> pg_backend_pid()";
    sqlx::query(sqlx::AssertSqlSafe(read_only(true))).execute(&mut admin).await.unwrap();
    sqlx::query(reconnect).execute(&mut admin).await.unwrap();
    let refused = wait_for_ping(&store, |r| matches!(r, Err(e) if e.to_string().contains("read-only"))).await;
    assert!(refused, "the readiness write fails on a read-only database");
    let answers: i32 = sqlx::query_scalar("SELECT 1").fetch_one(store.pool()).await.expect("it still answers reads");
    assert_eq!(answers, 1);
    sqlx::query(sqlx::AssertSqlSafe(read_only(false))).execute(&mut admin).await.unwrap();
    sqlx::query(reconnect).execute(&mut admin).await.unwrap();
    assert!(wait_for_ping(&store, |r| r.is_ok()).await, "ready again once it takes writes");
    let _ = admin.close().await;
}

/// A watch through a database outage: the SSE stream of a running job stays open while the
/// store cannot be read, and after `WATCH_STORE_OUTAGE` ends with an `interrupted` event (no
/// `id:`, a `retry:` hint) instead of going silent; resumed with `Last-Event-ID` once the
/// database is back, it delivers the rest up to the terminal event, every event once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_watch_through_a_database_outage_is_interrupted_then_resumes() {
    let Some(db) = fresh_db("a_watch_through_a_database_outage_is_interrupted_then_resumes").await else { return };
    let proxy = Proxy::start(postgres_addr()).await;
    // A lease longer than the outage: the job stays with its worker.
    let r = Replica::start(&db.url_via(proxy.addr), 1, 60.0, &[]);
    r.wait_ready(Duration::from_secs(30)).await;
    let long = json!({"inputs": {"problem": random_problem(9, 40, 3, 2)}, "settings": {"warm_start": {"kind": "sdp_full_horizon"}, "sdp": {"form": "split"}}});
    let (st, _, v) = submit(&r.http, "sdpgd", &long, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    wait_running(&r.http, &id, Duration::from_secs(60)).await;
    let url = format!("{}/jobs/{id}/events", r.http);
    let reader = tokio::spawn(sse_blocks(url.clone(), Duration::from_secs(90)));
    tokio::time::sleep(Duration::from_millis(300)).await;
    proxy.cut();
    let cut = Instant::now();
    let blocks = reader.await.unwrap();
    let held = cut.elapsed();
    let outage = sdpgd_server::ops::WATCH_STORE_OUTAGE;
    let last_block = blocks.last().expect("some events");
    assert!(last_block.contains("event: interrupted") || last_block.contains("event:interrupted"), "ends with `interrupted`: {blocks:?}");
    assert!(last_block.contains("retry:"), "with a retry hint: {last_block}");
    assert!(!last_block.lines().any(|l| l.starts_with("id:")), "no id, so Last-Event-ID stays the last job event: {last_block}");
    assert!(held >= outage - Duration::from_secs(1), "the watch rode out the first {outage:?} (ended after {held:?})");
    assert!(held < outage + Duration::from_secs(20), "and then ended ({held:?})");
    let ids: Vec<u64> = blocks.iter().filter_map(|b| parse_sse_block(b)).map(|e| e.id).collect();
    let last_id = *ids.last().expect("events before the cut");
    assert_eq!(ids, (1..=last_id).collect::<Vec<_>>());

    proxy.restore();
    r.wait_ready(Duration::from_secs(60)).await;
    let rest = read_sse(&url, Some(last_id), Duration::from_secs(300)).await;
    let rest_ids: Vec<u64> = rest.iter().map(|e| e.id).collect();
    assert_eq!(rest_ids, (last_id + 1..last_id + 1 + rest.len() as u64).collect::<Vec<_>>(), "the rest, every event once");
    let end = rest.last().expect("the terminal event");
    assert_eq!((end.event.as_str(), end.data["status"].as_str()), ("status", Some("successful")), "{end:?}");
    // Events the solve made during the outage were stored after it, not dropped: the whole log
    // has one row_result per output row and one completed.
    let all = read_sse(&url, None, Duration::from_secs(60)).await;
    let count = |kind: &str| all.iter().filter(|e| e.event == kind).count();
    let mut rows: Vec<u64> = all
        .iter()
        .filter(|e| e.event == "row_result")
        .flat_map(|e| e.data["rows"].as_array().cloned().unwrap_or_default())
        .filter_map(|r| r.as_u64())
        .collect();
    rows.sort();
    assert_eq!(rows, [0, 1], "{:?}", all.iter().map(|e| e.event.as_str()).collect::<Vec<_>>());
    assert_eq!(count("completed"), 1);
}

/// Every SSE block of a stream (comments and keep-alives left out) until the server ends it.
async fn sse_blocks(url: String, timeout: Duration) -> Vec<String> {
    use futures::StreamExt;
    let resp = reqwest::Client::new().get(&url).send().await.expect("sse");
    assert_eq!(resp.status(), 200, "{url}");
    let mut stream = resp.bytes_stream();
    let (mut buf, mut out) = (String::new(), Vec::new());
    let deadline = Instant::now() + timeout;
    loop {
        let next = tokio::time::timeout_at(deadline.into(), stream.next()).await.unwrap_or_else(|_| panic!("sse {url} did not end"));
        let Some(Ok(chunk)) = next else { break };
        buf.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(pos) = buf.find("\n\n") {
            let block: String = buf[..pos].to_string();
            buf.drain(..pos + 2);
            if block.lines().any(|l| !l.starts_with(':')) {
                out.push(block);
            }
        }
    }
    out
}

/// Ping until `done` holds for its outcome (a terminated connection fails once before the pool
/// reconnects); false after 10 s.
async fn wait_for_ping(store: &PgStore, done: impl Fn(&Result<(), sdpgd_server::store::StoreError>) -> bool) -> bool {
    let deadline = Instant::now() + Duration::from_secs(10);
    while Instant::now() < deadline {
        if done(&store.ping().await) {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    false
}

/// A job queued (or re-queued) through one store wakes an idle worker of another replica
/// through its relay at once (NOTIFY on `sdpgd_jobs_queued`), not at its next poll; a job that
/// starts running does not.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_queued_on_one_replica_wakes_the_idle_workers_of_another() {
    let Some(db) = fresh_db("a_job_queued_on_one_replica_wakes_the_idle_workers_of_another").await else { return };
    let a = Arc::new(PgStore::open(&db.url).await.unwrap());
    let b = Arc::new(PgStore::open(&db.url).await.unwrap());
    let queued = Arc::new(tokio::sync::Notify::new());
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let relay = b.clone().relay_events(EventHub::default(), queued.clone(), stop_rx).expect("a shared store relays");
    // The relay wakes a worker once when its LISTEN is in place (jobs queued before it).
    tokio::time::timeout(Duration::from_secs(5), queued.notified()).await.expect("the wake-up after LISTEN");
    let woken = |what: &'static str| {
        let q = queued.clone();
        async move { tokio::time::timeout(Duration::from_secs(2), q.notified()).await.unwrap_or_else(|_| panic!("no wake-up for {what}")) }
    };
    a.insert_job(new_job("q1", now_ms(), None, "h1"), 10).await.unwrap();
    woken("an insert").await;
    let (job, _) = a.claim_next("replica-a", 60_000).await.unwrap().unwrap();
    assert_eq!(job.id, "q1");
    assert!(tokio::time::timeout(Duration::from_millis(700), queued.notified()).await.is_err(), "a claim is not a queued job");
    a.requeue("q1", "replica-a", "test").await.unwrap();
    woken("a re-queue").await;
    stop_tx.send(true).unwrap();
    relay.await.unwrap();
}

/// The event relay: events another replica writes reach this replica's hub live (NOTIFY, no
/// polling anywhere in the hub); after the listener's connection drops, re-listen and replay
/// deliver what was written meanwhile, with no gap.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn relay_publishes_other_replicas_events_live_and_replays_after_a_dropped_listener() {
    let Some(db) = fresh_db("relay_publishes_other_replicas_events_live_and_replays_after_a_dropped_listener").await else { return };
    let proxy = Proxy::start(postgres_addr()).await;
    let a = Arc::new(PgStore::open(&db.url).await.unwrap());
    let b = Arc::new(PgStore::open(&db.url_via(proxy.addr)).await.unwrap());
    let hub = EventHub::default();
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let relay = b.clone().relay_events(hub.clone(), Default::default(), stop_rx).expect("a shared store relays");
    tokio::time::sleep(Duration::from_millis(300)).await; // LISTEN issued

    let mut rx = hub.subscribe("j");
    a.insert_job(new_job("j", now_ms(), None, "h"), 10).await.unwrap();
    let ev = recv(&mut rx).await;
    assert_eq!((ev.sequence, ev.data["status"].as_str()), (1, Some("accepted")));
    let (job, _) = a.claim_next("replica-a", 60_000).await.unwrap().unwrap();
    assert_eq!(job.id, "j");
    let ev = recv(&mut rx).await;
    assert_eq!((ev.sequence, ev.data["status"].as_str()), (2, Some("running")));
    // Live: each event reaches the other replica's hub within a fraction of a second.
    let mut lags = Vec::new();
    for i in 0..10 {
        let t = Instant::now();
        let sent = a.append_event("j", "progress", &json!({"iteration": i})).await.unwrap().unwrap();
        let got = recv(&mut rx).await;
        lags.push(t.elapsed());
        assert_eq!((got.sequence, got.data["iteration"].as_u64()), (sent.sequence, Some(i)));
    }
    lags.sort();
    assert!(lags[5] < Duration::from_millis(250), "median relay lag {:?}", lags[5]);
    // B's own events are published by B's writer, not echoed back by its relay.
    let own = b.append_event("j", "progress", &json!({"own": true})).await.unwrap().unwrap();
    assert!(tokio::time::timeout(Duration::from_millis(500), rx.recv()).await.is_err(), "own event {} echoed", own.sequence);

    // Cut B off: its listener connection dies. A keeps writing.
    proxy.cut();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut missed = Vec::new();
    for i in 0..5 {
        missed.push(a.append_event("j", "progress", &json!({"while_cut": i})).await.unwrap().unwrap().sequence);
    }
    tokio::time::sleep(Duration::from_millis(700)).await;
    assert!(rx.try_recv().is_err(), "nothing can arrive while cut");
    proxy.restore();
    // Re-listen, then replay from the last relayed sequence: every missed event, in order,
    // without a gap (B's own event, which the relay had skipped, comes along; watchers drop
    // what they already have by sequence).
    let mut got = Vec::new();
    while got.last() != missed.last() {
        got.push(recv(&mut rx).await.sequence);
    }
    got.retain(|s| *s != own.sequence);
    assert_eq!(got, missed);
    // Live again after the reconnect, up to the terminal event, which closes the channel.
    let done = a.finish("j", "replica-a", &fin(JobStatus::Successful, Some(json!({"ok": true})))).await.unwrap().unwrap();
    let fev = done.events.last().unwrap();
    let last = recv(&mut rx).await;
    assert_eq!(last.sequence, fev.sequence);
    assert!(last.is_terminal());
    assert!(matches!(
        tokio::time::timeout(Duration::from_secs(5), rx.recv()).await,
        Ok(Err(tokio::sync::broadcast::error::RecvError::Closed))
    ));
    // A job nobody watches here is not read at all (no channel is created for it).
    a.insert_job(new_job("unwatched", now_ms(), None, "h"), 10).await.unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(!hub.has_watchers("unwatched") && hub.watched_jobs().is_empty());
    let _ = stop_tx.send(true);
    tokio::time::timeout(Duration::from_secs(5), relay).await.expect("relay stops").unwrap();
}

/// The gRPC health status of the service (`grpc.health.v1`).
async fn grpc_health(grpc: &str) -> ServingStatus {
    use tonic::server::NamedService;
    let channel = tonic::transport::Endpoint::from_shared(grpc.to_string()).expect("grpc URL").connect().await.expect("grpc connect");
    let mut c = tonic_health::pb::health_client::HealthClient::new(channel);
    let service = <sdpgd_proto::v1::sdpgd_server::SdpgdServer<sdpgd_server::grpc::GrpcService> as NamedService>::NAME;
    let r = c.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.expect("health check");
    ServingStatus::try_from(r.into_inner().status).expect("status")
}

async fn recv(rx: &mut tokio::sync::broadcast::Receiver<JobEvent>) -> JobEvent {
    tokio::time::timeout(Duration::from_secs(10), rx.recv()).await.expect("relayed in time").expect("open channel")
}

fn quick_job(i: u64) -> (&'static str, Value) {
    ("sdpgd", json!({"inputs": {"problem": synthetic_problem(100 + i, 12)}, "settings": quick_settings()}))
}

async fn job_events(store: &PgStore, id: &str) -> Vec<JobEvent> {
    store.list_events(id, 0).await.unwrap()
}

fn statuses(evs: &[JobEvent]) -> Vec<String> {
    evs.iter().filter(|e| e.kind == "status").map(|e| e.data["status"].as_str().unwrap().to_string()).collect()
}

/// Two server processes on one database: a burst submitted to one of them is spread over both,
/// each job runs once; watchers on both replicas see every job's events live (the replica that
/// does not run a job gets them through NOTIFY: its arrival lags the running replica's by far
/// less than the watchers' 1 s store re-read would).
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_replicas_share_a_burst_each_job_runs_once_and_watchers_see_it_live_on_both() {
    let Some(db) = fresh_db("two_replicas_share_a_burst_each_job_runs_once_and_watchers_see_it_live_on_both").await else { return };
    // Started together on a fresh database (concurrent migrations).
    let a = Replica::start(&db.url, 1, 5.0, &[]);
    let b = Replica::start(&db.url, 1, 5.0, &[]);
    a.wait_ready(Duration::from_secs(30)).await;
    b.wait_ready(Duration::from_secs(30)).await;
    let n = 12u64;
    let mut ids = Vec::new();
    let mut watchers = Vec::new();
    for i in 0..n {
        let (process, body) = quick_job(i);
        let (st, _, v) = submit(&a.http, process, &body, Some(&format!("burst-{i}"))).await;
        assert_eq!(st, 201, "{v}");
        let id = v["jobID"].as_str().unwrap().to_string();
        for r in [&a, &b] {
            watchers.push((id.clone(), r.http.clone(), tokio::spawn(read_sse_timed(format!("{}/jobs/{id}/events", r.http), Duration::from_secs(240)))));
        }
        ids.push(id);
    }
    let mut seen: HashMap<(String, String), Vec<TimedSse>> = HashMap::new();
    for (id, http, h) in watchers {
        seen.insert((id, http), h.await.unwrap());
    }
    let store = PgStore::open(&db.url).await.unwrap();
    let mut lags = Vec::new();
    for id in &ids {
        let j = store.get_job(id).await.unwrap().unwrap();
        assert_eq!((j.status, j.attempts), (JobStatus::Successful, 1), "{id} ran once: {j:?}");
        assert!(store.get_result(id).await.unwrap().is_some());
        let evs = job_events(&store, id).await;
        assert_eq!(statuses(&evs), ["accepted", "running", "successful"], "{id}");
        for (k, e) in evs.iter().enumerate() {
            assert_eq!(e.sequence, k as u64 + 1);
        }
        // Both watchers saw the whole log, in order, ending with the terminal event.
        let wa = &seen[&(id.clone(), a.http.clone())];
        let wb = &seen[&(id.clone(), b.http.clone())];
        for w in [wa, wb] {
            assert_eq!(w.iter().map(|e| e.id).collect::<Vec<_>>(), evs.iter().map(|e| e.sequence).collect::<Vec<_>>(), "{id}");
            assert_eq!(w.last().unwrap().data["status"], "successful");
        }
        // Arrival lag between the two replicas' watchers for the events after the claim.
        for (ea, eb) in wa.iter().zip(wb).filter(|(e, _)| e.id >= 3) {
            lags.push(if ea.at > eb.at { ea.at - eb.at } else { eb.at - ea.at });
        }
    }
    lags.sort();
    let median = lags[lags.len() / 2];
    eprintln!("cross-replica watcher lag over {} events: median {median:?}, max {:?}", lags.len(), lags.last().unwrap());
    assert!(median < Duration::from_millis(250), "median cross-replica lag {median:?}: events are not live");
    // Spread over both replicas, and every job finished exactly once overall.
    let fa = a.counter("sdpgd_jobs_finished_total", "status=\"successful\"").await;
    let fb = b.counter("sdpgd_jobs_finished_total", "status=\"successful\"").await;
    eprintln!("jobs finished: replica A {fa}, replica B {fb}");
    assert_eq!(fa + fb, n as f64);
    assert!(fa >= 1.0 && fb >= 1.0, "the burst was spread over both replicas: A {fa}, B {fb}");
}

/// kill -9 one replica while it runs jobs: its leases expire, the other replica re-queues and
/// finishes them; no result lost or duplicated; watchers on the survivor, connected while the
/// jobs ran on the killed replica, follow them to completion.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn kill_9_one_replica_the_other_finishes_its_jobs_exactly_once() {
    let Some(db) = fresh_db("kill_9_one_replica_the_other_finishes_its_jobs_exactly_once").await else { return };
    let mut a = Replica::start(&db.url, 2, 2.0, &[]);
    a.wait_ready(Duration::from_secs(30)).await;
    // Two long jobs (full-horizon SDP in its split PSD form: long whatever the default form) occupy A's two workers; quick ones queue behind them.
    let mut ids = Vec::new();
    for i in 0..2 {
        let long = json!({"inputs": {"problem": random_problem(21 + i, 45, 3, 2)}, "settings": {"warm_start": {"kind": "sdp_full_horizon"}, "sdp": {"form": "split"}}});
        let (st, _, v) = submit(&a.http, "sdpgd", &long, Some(&format!("long-{i}"))).await;
        assert_eq!(st, 201, "{v}");
        ids.push(v["jobID"].as_str().unwrap().to_string());
    }
    let long_ids = ids.clone();
    for i in 0..4 {
        let (process, body) = quick_job(i);
        let (st, _, v) = submit(&a.http, process, &body, None).await;
        assert_eq!(st, 201, "{v}");
        ids.push(v["jobID"].as_str().unwrap().to_string());
    }
    for id in &long_ids {
        wait_running(&a.http, id, Duration::from_secs(60)).await;
    }
    // The survivor starts; watchers connect to it while A runs the long jobs.
    let b = Replica::start(&db.url, 2, 2.0, &[]);
    b.wait_ready(Duration::from_secs(30)).await;
    let watchers: Vec<_> = ids
        .iter()
        .map(|id| (id.clone(), tokio::spawn(read_sse_timed(format!("{}/jobs/{id}/events", b.http), Duration::from_secs(400)))))
        .collect();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let store = PgStore::open(&db.url).await.unwrap();
    for id in &long_ids {
        let j = store.get_job(id).await.unwrap().unwrap();
        assert!(j.status == JobStatus::Running && j.lease_owner.is_some(), "still running on A at the kill: {j:?}");
    }
    let killed_at = Instant::now();
    a.kill9();

    for (id, w) in watchers {
        let evs = w.await.unwrap();
        let last = evs.last().unwrap_or_else(|| panic!("{id}: no events"));
        assert_eq!(last.data["status"], "successful", "{id}: the watcher on the survivor saw it complete");
        for pair in evs.windows(2) {
            assert_eq!(pair[1].id, pair[0].id + 1, "{id}: gap-free");
        }
        if long_ids.contains(&id) {
            assert!(evs.iter().any(|e| e.at < killed_at && e.event == "status" && e.data["status"] == "running"), "{id}: watched while on A");
            assert!(evs.iter().any(|e| e.at > killed_at && e.data["status"] == "accepted"), "{id}: saw the re-queue");
        }
    }
    eprintln!("all jobs complete {:?} after the kill", killed_at.elapsed());
    for id in &ids {
        let j = store.get_job(id).await.unwrap().unwrap();
        assert_eq!(j.status, JobStatus::Successful, "{j:?}");
        let evs = job_events(&store, id).await;
        assert_eq!(evs.iter().filter(|e| e.is_terminal()).count(), 1, "{id} ended once");
        let results: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM job_results WHERE job_id = $1").bind(id).fetch_one(store.pool()).await.unwrap();
        assert_eq!(results, 1, "{id}: one result");
        if long_ids.contains(id) {
            assert_eq!(j.attempts, 2, "{id} was interrupted once");
            assert_eq!(statuses(&evs), ["accepted", "running", "accepted", "running", "successful"]);
            assert!(evs.iter().any(|e| e.kind == "status" && e.data["message"].as_str().is_some_and(|m| m.contains("re-queued after an interrupted attempt 1"))));
        }
    }
    let fb = b.counter("sdpgd_jobs_finished_total", "status=\"successful\"").await;
    assert!(fb >= long_ids.len() as f64, "the survivor finished the killed replica's jobs ({fb})");
}

/// A replica cut off from the database (a TCP proxy between it and PostgreSQL) reports
/// not-ready (`/readyz` 503, gRPC health NOT_SERVING), still answers what needs no database,
/// fails store reads quickly with 503, and recovers (ready, serving, reads, new jobs run) when
/// the database comes back.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_replica_that_loses_the_database_is_not_ready_and_recovers() {
    let Some(db) = fresh_db("a_replica_that_loses_the_database_is_not_ready_and_recovers").await else { return };
    let proxy = Proxy::start(postgres_addr()).await;
    let r = Replica::start(&db.url_via(proxy.addr), 1, 3.0, &[]);
    r.wait_ready(Duration::from_secs(30)).await;
    let (process, body) = quick_job(0);
    let (_, _, v) = submit(&r.http, process, &body, None).await;
    let id = v["jobID"].as_str().unwrap().to_string();
    wait_terminal(&r.http, &id, Duration::from_secs(120)).await;

    proxy.cut();
    let t0 = Instant::now();
    loop {
        let st = reqwest::get(format!("{}/readyz", r.http)).await.unwrap().status();
        if st == 503 {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(15), "still ready without a database");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    eprintln!("not ready {:?} after the cut", t0.elapsed());
    let c = reqwest::Client::builder().timeout(Duration::from_secs(20)).build().unwrap();
    for path in ["/healthz", "/processes", "/processes/sdpgd", "/openapi.json", "/metrics"] {
        let st = c.get(format!("{}{path}", r.http)).send().await.unwrap().status();
        assert_eq!(st, 200, "{path} needs no database");
    }
    let t = Instant::now();
    let resp = c.get(format!("{}/jobs/{id}", r.http)).send().await.unwrap();
    assert_eq!(resp.status(), 503);
    let problem: Value = resp.json().await.unwrap();
    assert!(problem["detail"].as_str().is_some_and(|d| !d.is_empty()), "{problem}");
    assert!(t.elapsed() < Duration::from_secs(10), "a store read fails within the pool timeout: {:?}", t.elapsed());
    let (st, _, v) = submit(&r.http, process, &body, None).await;
    assert_eq!(st, 503, "submit without a database: {v}");
    // gRPC health follows readiness (checked every 2 s).
    let t0 = Instant::now();
    while grpc_health(&r.grpc).await != ServingStatus::NotServing {
        assert!(t0.elapsed() < Duration::from_secs(15), "gRPC health still SERVING without a database");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }

    proxy.restore();
    let t0 = Instant::now();
    r.wait_ready(Duration::from_secs(30)).await;
    eprintln!("ready again {:?} after the restore", t0.elapsed());
    let (st, j) = get_json(&format!("{}/jobs/{id}", r.http)).await;
    assert_eq!((st, j["status"].as_str()), (200, Some("successful")));
    let t0 = Instant::now();
    while grpc_health(&r.grpc).await != ServingStatus::Serving {
        assert!(t0.elapsed() < Duration::from_secs(15), "gRPC health not SERVING again");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let (st, _, v) = submit(&r.http, process, &quick_job(1).1, None).await;
    assert_eq!(st, 201, "{v}");
    let done = wait_terminal(&r.http, v["jobID"].as_str().unwrap(), Duration::from_secs(120)).await;
    assert_eq!(done["status"], "successful");
}

/// The kill-at-`completed` experiment on PostgreSQL (as `durability.rs` does on SQLite): SIGKILL
/// the replica the moment a job's `completed` event reaches a watcher, three times. The finish is
/// one transaction (result, `completed`, terminal status), so after a restart each job is
/// successful with its result, ran once, and has one `completed` and one terminal event.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn kill_9_at_completed_on_postgres_never_reruns_or_fails_a_solved_job() {
    let Some(db) = fresh_db("kill_9_at_completed_on_postgres_never_reruns_or_fails_a_solved_job").await else { return };
    let mut ids = Vec::new();
    for round in 0..3u64 {
        let mut r = Replica::start(&db.url, 1, 2.0, &[]);
        r.wait_ready(Duration::from_secs(30)).await;
        let body = json!({"inputs": {"problem": synthetic_problem(200 + round, 12)}, "settings": quick_settings()});
        let (st, _, v) = submit(&r.http, "sdpgd", &body, None).await;
        assert_eq!(st, 201, "{v}");
        let id = v["jobID"].as_str().unwrap().to_string();
        watch_until(&format!("{}/jobs/{id}/events", r.http), "completed", Duration::from_secs(120)).await;
        r.child.kill().expect("SIGKILL");
        r.child.wait().unwrap();
        ids.push(id);
    }
    let mut r = Replica::start(&db.url, 1, 2.0, &[]);
    r.wait_ready(Duration::from_secs(30)).await;
    assert_successful_after_one_attempt(&r.http, &ids).await;
    r.child.kill().unwrap();
    r.child.wait().unwrap();
    let store = PgStore::open(&db.url).await.unwrap();
    assert_finished_exactly_once(&store, &ids).await;
}

/// How long the finish-outage tests keep the store away: over three 2 s leases.
const FINISH_OUTAGE: Duration = Duration::from_secs(7);

/// A database outage exactly between a solve's last event and its finish, longer than the
/// lease: the proxy cuts the replica off from PostgreSQL the moment the finish transaction
/// sends its `completed` event (the job's update and its result already sent in that
/// transaction, which PostgreSQL rolls back when the connection drops), for 7 s with a 2 s
/// lease. (The `completed` event is written by the finish itself, so a watcher that sees it has
/// seen the finish commit: the cut has to come from the connection.) The worker retries its
/// finish; the replica's own maintenance loop, which re-queues expired leases, must renew this
/// one instead. The job ends successful after one attempt with one result, one `completed`, one
/// terminal event and no `failed` or second `running` on the way.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_outage_in_the_finish_longer_than_the_lease_neither_reruns_nor_fails_the_job() {
    let Some(db) = fresh_db("an_outage_in_the_finish_longer_than_the_lease_neither_reruns_nor_fails_the_job").await else { return };
    let proxy = Proxy::start(postgres_addr()).await;
    let r = Replica::start(&db.url_via(proxy.addr), 1, 2.0, &[]);
    r.wait_ready(Duration::from_secs(30)).await;
    let tripped = proxy.cut_when_sent(b"completed");
    let body = json!({"inputs": {"problem": synthetic_problem(300, 12)}, "settings": quick_settings()});
    let (st, _, v) = submit(&r.http, "sdpgd", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let cut_at = tokio::time::timeout(Duration::from_secs(120), tripped).await.expect("the finish never reached the proxy").unwrap();

    // The premise, read past the proxy: still running, its lease expired during the outage.
    let direct = PgStore::open(&db.url).await.unwrap();
    tokio::time::sleep(Duration::from_secs(3)).await;
    let during = direct.get_job(&id).await.unwrap().unwrap();
    assert_eq!(during.status, JobStatus::Running, "{during:?}");
    assert!(during.lease_expires_ms.is_some_and(|t| t < now_ms()), "the lease expired during the outage: {during:?}");
    assert!(direct.get_result(&id).await.unwrap().is_none(), "the cut finish stored nothing");

    tokio::time::sleep_until((cut_at + FINISH_OUTAGE).into()).await;
    proxy.restore();
    let restored = Instant::now();
    r.wait_ready(Duration::from_secs(30)).await;
    let done = wait_terminal(&r.http, &id, Duration::from_secs(60)).await;
    eprintln!("finished {:?} after the restore ({:?} outage, 2 s lease)", restored.elapsed(), FINISH_OUTAGE);
    assert_successful_after_one_attempt(&r.http, std::slice::from_ref(&id)).await;
    assert_eq!(done["status"], "successful", "{done}");
    assert_finished_exactly_once(&direct, std::slice::from_ref(&id)).await;
    let results: i64 = sqlx::query_scalar("SELECT count(*) FROM job_results WHERE job_id = $1").bind(&id).fetch_one(direct.pool()).await.unwrap();
    assert_eq!(results, 1);
}
