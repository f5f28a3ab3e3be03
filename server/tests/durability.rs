//! Durability: the `sdpgd-server` binary as a separate process, killed with SIGKILL while jobs
//! are queued and running, then restarted on the same data directory. Every accepted job must
//! end exactly once, successfully, with its result and its attempts recorded.

mod common;

use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use sdpgd_server::model::{JobEvent, JobRecord, JobStatus, NewJob, Page, RunSummary, now_ms};
use sdpgd_server::runs::{Frame, GeodeticOrigin, Run, RunBatch, VehicleModel};
use sdpgd_server::store::sqlite::SqliteStore;
use sdpgd_server::store::{
    AppendOutcome, CancelOutcome, Finish, Finished, Heartbeat, InsertOutcome, JobFilter, JobStore, ModelOutcome, Recovery, StoreError,
};
use serde_json::{Value, json};

fn start(dir: &std::path::Path) -> ServerProcess {
    spawn_server(dir, &[("SDPGD_LEASE_S", "2")])
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn kill_9_while_queued_and_running_then_every_job_ends_exactly_once() {
    let dir = tempfile::tempdir().unwrap();
    let mut p = start(dir.path());
    // One long job (full-horizon SDP in its split PSD form, so that it stays long whatever the default form; then GD with the Laplace posterior) holds the only worker; the rest queue.
    let long = json!({"inputs": {"problem": random_problem(11, 40, 3, 2)}, "settings": {"warm_start": {"kind": "sdp_full_horizon"}, "sdp": {"form": "split"}}});
    let (st, _, v) = submit(&p.http, "sdpgd", &long, Some("long")).await;
    assert_eq!(st, 201, "{v}");
    let long_id = v["jobID"].as_str().unwrap().to_string();
    let mut ids = vec![long_id.clone()];
    for i in 0..4 {
        let (process, body) = if i % 2 == 0 {
            ("smoother", json!({"inputs": {"problem": synthetic_problem(i, 15)}}))
        } else {
            ("sdpgd", json!({"inputs": {"problem": synthetic_problem(i, 10)}, "settings": quick_settings()}))
        };
        let (st, _, v) = submit(&p.http, process, &body, Some(&format!("q{i}"))).await;
        assert_eq!(st, 201, "{v}");
        ids.push(v["jobID"].as_str().unwrap().to_string());
    }
    // Wait until the long job runs, then kill -9.
    wait_running(&p.http, &long_id, Duration::from_secs(30)).await;
    tokio::time::sleep(Duration::from_millis(200)).await;
    let (_, queued) = get_json(&format!("{}/jobs?status=accepted", p.http)).await;
    assert!(!queued["jobs"].as_array().unwrap().is_empty(), "some jobs must still be queued at the kill");
    p.child.kill().expect("SIGKILL");
    p.child.wait().unwrap();

    // Restart on the same data directory.
    let mut p = start(dir.path());
    for id in &ids {
        let done = wait_terminal(&p.http, id, Duration::from_secs(300)).await;
        assert_eq!(done["status"], "successful", "{done}");
        let (st, r) = get_json(&format!("{}/jobs/{id}/results", p.http)).await;
        assert_eq!(st, 200, "{r}");
        assert!(r.get("theta").is_some());
    }
    let (_, long_view) = get_json(&format!("{}/jobs/{long_id}", p.http)).await;
    assert_eq!(long_view["attempts"], 2, "the interrupted job ran twice: {long_view}");
    // The idempotency keys survived: resubmitting returns the same job.
    let (st, _, v) = submit(&p.http, "sdpgd", &long, Some("long")).await;
    assert_eq!((st, v["jobID"].as_str()), (200, Some(long_id.as_str())));
    p.child.kill().unwrap();
    p.child.wait().unwrap();

    // Exactly one terminal status event per job, in a gap-free sequence.
    let store = SqliteStore::open_dir(dir.path()).await.unwrap();
    for id in &ids {
        let evs = store.list_events(id, 0).await.unwrap();
        for (i, e) in evs.iter().enumerate() {
            assert_eq!(e.sequence, i as u64 + 1);
        }
        let terminal = evs.iter().filter(|e| e.is_terminal()).count();
        assert_eq!(terminal, 1, "job {id} ended {terminal} times");
        assert!(evs.last().unwrap().is_terminal());
        let statuses: Vec<&str> = evs.iter().filter(|e| e.kind == "status").map(|e| e.data["status"].as_str().unwrap()).collect();
        if id == &long_id {
            assert_eq!(statuses, ["accepted", "running", "accepted", "running", "successful"]);
        } else {
            assert_eq!(statuses, ["accepted", "running", "successful"]);
        }
    }
}

#[tokio::test]
async fn interrupted_jobs_over_the_attempt_limit_fail_with_the_reason() {
    let dir = tempfile::tempdir().unwrap();
    let store = SqliteStore::open_dir(dir.path()).await.unwrap();
    let job = |id: &str| NewJob {
        id: id.into(),
        process_id: "smoother".into(),
        request: json!({}),
        request_hash: "h".into(),
        idempotency_key: None,
        runs: vec![],
        created_ms: now_ms(),
        request_id: None,
    };
    store.insert_job(job("a"), 10).await.unwrap();
    store.insert_job(job("b"), 10).await.unwrap();
    let (a, _) = store.claim_next("dead-worker", 60_000).await.unwrap().unwrap();
    assert_eq!((a.id.as_str(), a.attempts, a.status), ("a", 1, JobStatus::Running));
    // A live lease is not touched by the periodic (expired-only) recovery …
    assert!(store.recover(1, false).await.unwrap().failed.is_empty());
    // … but at start-up every running job is interrupted: over the limit of 1 → failed.
    let r = store.recover(1, true).await.unwrap();
    assert_eq!(r.failed, vec!["a".to_string()]);
    let a = store.get_job("a").await.unwrap().unwrap();
    assert_eq!(a.status, JobStatus::Failed);
    let err = a.error.unwrap();
    assert_eq!(err.code, "attempts_exhausted");
    assert!(err.message.contains("attempt 1 of at most 1"), "{}", err.message);
    // Under the limit → re-queued, and the next claim is attempt 2.
    let (b, _) = store.claim_next("w", 60_000).await.unwrap().unwrap();
    assert_eq!(b.id, "b");
    let r = store.recover(3, true).await.unwrap();
    assert_eq!(r.requeued, vec!["b".to_string()]);
    let (b, _) = store.claim_next("w2", 60_000).await.unwrap().unwrap();
    assert_eq!(b.attempts, 2);
    // Only the lease owner can finish it.
    let fin = |status| sdpgd_server::store::Finish { status, message: String::new(), error: None, result: Some(json!({"x": 1})), events: vec![] };
    assert!(store.finish("b", "w", &fin(JobStatus::Successful)).await.unwrap().is_none());
    assert!(store.finish("b", "w2", &fin(JobStatus::Successful)).await.unwrap().is_some());
    assert!(store.finish("b", "w2", &fin(JobStatus::Successful)).await.unwrap().is_none(), "a result is stored once");
    assert_eq!(store.get_result("b").await.unwrap(), Some(json!({"x": 1})));
    // A full queue refuses without writing.
    store.insert_job(job("c"), 1).await.unwrap();
    assert!(matches!(store.insert_job(job("d"), 1).await.unwrap(), sdpgd_server::store::InsertOutcome::QueueFull));
    assert!(store.get_job("d").await.unwrap().is_none());
}

#[test]
fn estimate_subcommand_solves_a_file_and_exits_2_on_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.json");
    std::fs::write(&good, synthetic_problem(3, 8).to_string()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sdpgd-server")).args(["estimate"]).arg(&good).args(["--batch-size", "4"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).expect("one JSON object on stdout");
    assert_eq!(v["method"], "sdpgd");
    assert_eq!(v["structure"]["form"], "structured");
    assert_eq!(v["theta"].as_array().unwrap().len(), 8);
    assert_eq!(v["warm_start"], "sdp_batched(4)");
    let out = Command::new(env!("CARGO_BIN_EXE_sdpgd-server")).args(["estimate"]).arg(&good).args(["--method", "smoother"]).output().unwrap();
    assert!(out.status.success());
    let mut bad = synthetic_problem(3, 8);
    bad["measurements"][4] = json!([1.0]);
    let badf = dir.path().join("bad.json");
    std::fs::write(&badf, bad.to_string()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sdpgd-server")).args(["estimate"]).arg(&badf).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("measurements"), "the message names the field: {err}");
    let out = Command::new(env!("CARGO_BIN_EXE_sdpgd-server")).args(["estimate"]).arg(&good).args(["--batch-size", "0"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("warm_start.batch_size"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn graceful_shutdown_requeues_running_jobs_after_the_grace_period() {
    let s = TestServer::start(|c| {
        c.workers = 1;
        c.shutdown_grace_s = 0.2;
    })
    .await;
    let long = json!({"inputs": {"problem": random_problem(12, 40, 3, 2)}, "settings": {"warm_start": {"kind": "sdp_full_horizon"}, "sdp": {"form": "split"}}});
    let (_, _, v) = submit(&s.http, "sdpgd", &long, None).await;
    let id = v["jobID"].as_str().unwrap().to_string();
    wait_running(&s.http, &id, Duration::from_secs(30)).await;
    let dir = s.dir.path().to_path_buf();
    let stopping = Instant::now();
    // Keep the temp dir alive past `stop`.
    let TestServerParts { dir: tmp, server } = split(s);
    server.stop().await;
    assert!(stopping.elapsed() < Duration::from_secs(10), "shutdown took {:?}", stopping.elapsed());
    let store = SqliteStore::open_dir(&dir).await.unwrap();
    let j = store.get_job(&id).await.unwrap().unwrap();
    assert_eq!(j.status, JobStatus::Accepted, "re-queued at shutdown: {j:?}");
    assert_eq!(j.message, "re-queued at shutdown");
    assert_eq!(j.attempts, 0, "a re-queue at shutdown gives its attempt back");
    drop(tmp);
}

struct TestServerParts {
    dir: tempfile::TempDir,
    server: TestServer,
}

fn split(mut s: TestServer) -> TestServerParts {
    let dir = std::mem::replace(&mut s.dir, tempfile::tempdir().unwrap());
    TestServerParts { dir, server: s }
}

/// The kill-at-`completed` experiment: SIGKILL the server the moment a job's `completed` event
/// reaches a watcher, several times. The `completed` summary is stored in the transaction that
/// stores the result and makes the job successful, so a job seen `completed` is finished: after
/// the restart it is successful with its result, ran once, and has one `completed` and one
/// terminal status event — never re-run, never `failed` with "worker lost".
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn kill_9_at_completed_never_reruns_or_fails_a_solved_job() {
    let dir = tempfile::tempdir().unwrap();
    let mut ids = Vec::new();
    for round in 0..4u64 {
        let mut p = start(dir.path());
        let body = json!({"inputs": {"problem": synthetic_problem(100 + round, 12)}, "settings": quick_settings()});
        let (st, _, v) = submit(&p.http, "sdpgd", &body, None).await;
        assert_eq!(st, 201, "{v}");
        let id = v["jobID"].as_str().unwrap().to_string();
        watch_until(&format!("{}/jobs/{id}/events", p.http), "completed", Duration::from_secs(120)).await;
        p.child.kill().expect("SIGKILL");
        p.child.wait().unwrap();
        ids.push(id);
    }
    // Restart once more: recovery must find nothing of these jobs to re-run.
    let mut p = start(dir.path());
    assert_successful_after_one_attempt(&p.http, &ids).await;
    p.child.kill().unwrap();
    p.child.wait().unwrap();
    let store = SqliteStore::open_dir(dir.path()).await.unwrap();
    assert_finished_exactly_once(&store, &ids).await;
}

/// A clean stop checkpoints SQLite's write-ahead log into the database file and removes it, so
/// the stopped store is `sdpgd.db` alone (a copy of that file is a complete backup).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clean_shutdown_leaves_no_write_ahead_log() {
    let s = TestServer::start(|c| c.workers = 1).await;
    let (st, _, v) = submit(&s.http, "smoother", &json!({"inputs": {"problem": synthetic_problem(3, 10)}}), None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    wait_terminal(&s.http, &id, Duration::from_secs(60)).await;
    let TestServerParts { dir: tmp, server } = split(s);
    server.stop().await;
    let files: Vec<String> = std::fs::read_dir(tmp.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert!(files.iter().any(|f| f == "sdpgd.db"), "{files:?}");
    assert!(!files.iter().any(|f| f.ends_with("-wal") || f.ends_with("-shm")), "WAL left beside the database: {files:?}");
    // The database file alone holds the job.
    let copy = tempfile::tempdir().unwrap();
    std::fs::copy(tmp.path().join("sdpgd.db"), copy.path().join("sdpgd.db")).unwrap();
    let store = SqliteStore::open_dir(copy.path()).await.unwrap();
    assert_eq!(store.get_job(&id).await.unwrap().unwrap().status, JobStatus::Successful);
}

/// An outage of the embedded store, injected at the trait: every call fails for `outage` from the
/// moment a successful job's finish is first attempted (that finish fails too) — on SQLite, where
/// no proxy can cut a connection, the database outage exactly between a solve's last event and
/// its finish.
struct OutageAtFinish {
    inner: Arc<dyn JobStore>,
    outage: Duration,
    began: Arc<Mutex<Option<Instant>>>,
}

impl OutageAtFinish {
    fn gate(&self) -> Result<(), StoreError> {
        match *self.began.lock().unwrap() {
            Some(t) if t.elapsed() < self.outage => Err(StoreError::Unavailable("injected outage".into())),
            _ => Ok(()),
        }
    }
}

#[async_trait::async_trait]
impl JobStore for OutageAtFinish {
    async fn ping(&self) -> Result<(), StoreError> {
        self.gate()?;
        self.inner.ping().await
    }
    async fn close(&self) -> Result<(), StoreError> {
        self.inner.close().await
    }
    fn is_shared(&self) -> bool {
        self.inner.is_shared()
    }
    async fn insert_job(&self, job: NewJob, max_queued: usize) -> Result<InsertOutcome, StoreError> {
        self.gate()?;
        self.inner.insert_job(job, max_queued).await
    }
    async fn claim_next(&self, owner: &str, lease_ms: i64) -> Result<Option<(JobRecord, JobEvent)>, StoreError> {
        self.gate()?;
        self.inner.claim_next(owner, lease_ms).await
    }
    async fn heartbeat(&self, id: &str, owner: &str, lease_ms: i64) -> Result<Heartbeat, StoreError> {
        self.gate()?;
        self.inner.heartbeat(id, owner, lease_ms).await
    }
    async fn set_progress(&self, id: &str, owner: &str, progress: u8, message: &str) -> Result<(), StoreError> {
        self.gate()?;
        self.inner.set_progress(id, owner, progress, message).await
    }
    async fn append_event(&self, id: &str, kind: &str, data: &Value) -> Result<Option<JobEvent>, StoreError> {
        self.gate()?;
        self.inner.append_event(id, kind, data).await
    }
    async fn finish(&self, id: &str, owner: &str, finish: &Finish) -> Result<Option<Finished>, StoreError> {
        if finish.status == JobStatus::Successful {
            self.began.lock().unwrap().get_or_insert_with(Instant::now);
        }
        self.gate()?;
        self.inner.finish(id, owner, finish).await
    }
    async fn requeue(&self, id: &str, owner: &str, message: &str) -> Result<Option<(JobRecord, JobEvent)>, StoreError> {
        self.gate()?;
        self.inner.requeue(id, owner, message).await
    }
    async fn request_cancel(&self, id: &str) -> Result<Option<CancelOutcome>, StoreError> {
        self.gate()?;
        self.inner.request_cancel(id).await
    }
    async fn get_job(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        self.gate()?;
        self.inner.get_job(id).await
    }
    async fn get_result(&self, id: &str) -> Result<Option<Value>, StoreError> {
        self.gate()?;
        self.inner.get_result(id).await
    }
    async fn list_events(&self, id: &str, after: u64) -> Result<Vec<JobEvent>, StoreError> {
        self.gate()?;
        self.inner.list_events(id, after).await
    }
    async fn list_jobs(&self, filter: &JobFilter) -> Result<Page<JobRecord>, StoreError> {
        self.gate()?;
        self.inner.list_jobs(filter).await
    }
    async fn delete_job(&self, id: &str) -> Result<Option<JobRecord>, StoreError> {
        self.gate()?;
        self.inner.delete_job(id).await
    }
    async fn recover(&self, max_attempts: u32, all_running: bool) -> Result<Recovery, StoreError> {
        self.gate()?;
        self.inner.recover(max_attempts, all_running).await
    }
    async fn purge_finished(&self, before_ms: i64) -> Result<u64, StoreError> {
        self.gate()?;
        self.inner.purge_finished(before_ms).await
    }
    async fn counts(&self) -> Result<Vec<(JobStatus, u64)>, StoreError> {
        self.gate()?;
        self.inner.counts().await
    }
    async fn create_run(&self, id: &str, run: &Run, open: bool) -> Result<RunSummary, StoreError> {
        self.gate()?;
        self.inner.create_run(id, run, open).await
    }
    async fn append_batch(&self, id: &str, batch: &RunBatch, max_samples: u64) -> Result<AppendOutcome, StoreError> {
        self.gate()?;
        self.inner.append_batch(id, batch, max_samples).await
    }
    async fn set_run_model(&self, id: &str, model: Option<&VehicleModel>) -> Result<ModelOutcome, StoreError> {
        self.gate()?;
        self.inner.set_run_model(id, model).await
    }
    async fn close_run(&self, id: &str) -> Result<Option<RunSummary>, StoreError> {
        self.gate()?;
        self.inner.close_run(id).await
    }
    async fn get_run(&self, id: &str) -> Result<Option<RunSummary>, StoreError> {
        self.gate()?;
        self.inner.get_run(id).await
    }
    async fn get_run_data(&self, id: &str) -> Result<Option<(RunSummary, Run)>, StoreError> {
        self.gate()?;
        self.inner.get_run_data(id).await
    }
    async fn get_run_place(&self, id: &str) -> Result<Option<(Frame, Option<GeodeticOrigin>)>, StoreError> {
        self.gate()?;
        self.inner.get_run_place(id).await
    }
    async fn list_runs(&self, limit: usize, cursor: Option<&str>) -> Result<Page<RunSummary>, StoreError> {
        self.gate()?;
        self.inner.list_runs(limit, cursor).await
    }
    async fn delete_run(&self, id: &str) -> Result<bool, StoreError> {
        self.gate()?;
        self.inner.delete_run(id).await
    }
}

/// The store outage of `postgres.rs::an_outage_in_the_finish_longer_than_the_lease_neither_reruns_nor_fails_the_job`
/// on SQLite: every store call fails for 7 s from the job's first finish attempt, with a 2 s
/// lease and the maintenance loop (which re-queues expired leases) running every 2 s. The job
/// ends successful after one attempt, its result and `completed` stored once, never `failed`.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_outage_in_the_finish_longer_than_the_lease_neither_reruns_nor_fails_the_job_on_sqlite() {
    let outage = Duration::from_secs(7);
    let began: Arc<Mutex<Option<Instant>>> = Arc::default();
    let inner: Arc<Mutex<Option<Arc<dyn JobStore>>>> = Arc::default();
    let (b, i) = (began.clone(), inner.clone());
    let s = TestServer::start_with_store(
        |c| {
            c.workers = 1;
            c.lease_s = 2.0;
        },
        move |store| -> Arc<dyn JobStore> {
            *i.lock().unwrap() = Some(store.clone());
            Arc::new(OutageAtFinish { inner: store, outage, began: b })
        },
    )
    .await;
    let inner = inner.lock().unwrap().clone().unwrap();
    let body = json!({"inputs": {"problem": synthetic_problem(300, 12)}, "settings": quick_settings()});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let t0 = Instant::now();
    let cut_at = loop {
        if let Some(t) = *began.lock().unwrap() {
            break t;
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "the job never reached its finish");
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    // The premise, read past the outage: still running, its lease expired.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let during = inner.get_job(&id).await.unwrap().unwrap();
    assert_eq!(during.status, JobStatus::Running, "{during:?}");
    assert!(during.lease_expires_ms.is_some_and(|t| t < now_ms()), "the lease expired during the outage: {during:?}");
    assert!(inner.get_result(&id).await.unwrap().is_none());

    tokio::time::sleep_until((cut_at + outage + Duration::from_millis(50)).into()).await;
    let done = wait_terminal(&s.http, &id, Duration::from_secs(60)).await;
    eprintln!("finished {:?} after the outage ({outage:?}, 2 s lease)", (cut_at + outage).elapsed());
    assert_eq!(done["status"], "successful", "{done}");
    assert_successful_after_one_attempt(&s.http, std::slice::from_ref(&id)).await;
    assert_finished_exactly_once(inner.as_ref(), std::slice::from_ref(&id)).await;
    s.stop().await;
}
