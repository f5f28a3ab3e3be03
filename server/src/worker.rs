//! The worker pool: `workers` async tasks, each claiming one job at a time from the store and
//! running its solve on the blocking pool (never on the async runtime), with a lease heartbeat,
//! an event pump (store first, then the live channel) and cooperative cancellation.
//!
//! One job is one pass down [`run_job`]'s steps: [`decode_request`] → [`load_runs`] →
//! [`spawn_event_pump`] → [`spawn_heartbeat`] → [`solve_on_blocking_pool`] →
//! [`outcome_to_finish`] → [`finish`].

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use estimator::{CancelToken, ProgressEvent, Stage};
use serde_json::{Value, json};
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tracing::Instrument;

use crate::exec::{self, ExecuteRequest, JobFailure, JobHooks, LoadedRuns};
use crate::model::{JobErrorInfo, JobRecord, JobStatus};
use crate::ops::Ctx;
use crate::store::{Finish, Finished};

/// Start the workers. They stop claiming when `stop` becomes true and return once their
/// current job has finished or been re-queued.
pub fn spawn_workers(ctx: Arc<Ctx>, stop: watch::Receiver<bool>) -> Vec<JoinHandle<()>> {
    (0..ctx.config.workers)
        .map(|i| {
            let ctx = ctx.clone();
            let stop = stop.clone();
            tokio::spawn(async move { worker_loop(ctx, i, stop).await })
        })
        .collect()
}

fn lease_ms(ctx: &Ctx) -> i64 {
    (ctx.config.lease_s * 1000.0) as i64
}

async fn worker_loop(ctx: Arc<Ctx>, index: usize, mut stop: watch::Receiver<bool>) {
    let owner = format!("{}-w{index}", ctx.instance_id);
    loop {
        if *stop.borrow() {
            return;
        }
        match ctx.store.claim_next(&owner, lease_ms(&ctx)).await {
            Ok(Some((job, ev))) => {
                ctx.hub.publish(&job.id, ev);
                let span = tracing::info_span!("job", job_id = %job.id, process = %job.process_id, request_id = job.request_id.as_deref().unwrap_or(""), attempt = job.attempts);
                let _held = HeldLease::new(&ctx, &job.id, &owner);
                run_job(&ctx, job, &owner).instrument(span).await;
            }
            Ok(None) => {
                tokio::select! {
                    _ = ctx.queued.notified() => {}
                    _ = tokio::time::sleep(Duration::from_millis(500)) => {}
                    _ = stop.changed() => {}
                }
            }
            Err(e) => {
                tracing::warn!(error = %e, "claiming a job failed");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
}

/// A lease a worker here holds, listed in [`Ctx::leases`] while this guard lives (from the claim
/// until the job's outcome is stored or given up).
struct HeldLease<'a> {
    ctx: &'a Ctx,
    id: String,
}

impl<'a> HeldLease<'a> {
    fn new(ctx: &'a Ctx, id: &str, owner: &str) -> Self {
        ctx.leases.lock().unwrap_or_else(|e| e.into_inner()).insert(id.to_string(), owner.to_string());
        HeldLease { ctx, id: id.to_string() }
    }
}

impl Drop for HeldLease<'_> {
    fn drop(&mut self) {
        self.ctx.leases.lock().unwrap_or_else(|e| e.into_inner()).remove(&self.id);
    }
}

/// Renew the lease of every job a worker here holds ([`Ctx::leases`]); false when the store
/// failed for any of them. The maintenance loop calls this before it recovers expired leases:
/// a worker retrying its finish through an outage renews only between retries (up to
/// [`FINISH_RETRY_MAX`] apart), so without this the first recovery after the outage could
/// re-queue the job it is about to finish.
pub async fn renew_held_leases(ctx: &Ctx) -> bool {
    let held: Vec<(String, String)> =
        ctx.leases.lock().unwrap_or_else(|e| e.into_inner()).iter().map(|(id, owner)| (id.clone(), owner.clone())).collect();
    let mut ok = true;
    for (id, owner) in held {
        if let Err(e) = ctx.store.heartbeat(&id, &owner, lease_ms(ctx)).await {
            tracing::warn!(job_id = %id, error = %e, "could not renew a lease held here");
            ok = false;
        }
    }
    ok
}

/// Events from the solver threads to the pump.
enum Msg {
    Event(String, Value),
    Progress(u8, String),
}

/// What the solve on the blocking pool returned (the join error: it panicked or was aborted).
type Outcome = Result<Result<Value, JobFailure>, tokio::task::JoinError>;

fn size_label(n_t: usize) -> &'static str {
    match n_t {
        0..=50 => "n_t<=50",
        51..=500 => "n_t<=500",
        501..=5000 => "n_t<=5000",
        _ => "n_t>5000",
    }
}

/// A failed job's [`Finish`] with the error `code`.
fn failed(code: &str, msg: String) -> Finish {
    Finish { status: JobStatus::Failed, message: msg.clone(), error: Some(JobErrorInfo::new(code, msg)), result: None, events: vec![] }
}

/// One claimed job, from its request to its stored outcome.
async fn run_job(ctx: &Arc<Ctx>, job: JobRecord, owner: &str) {
    let started = Instant::now();
    tracing::info!("job started");
    let prepared = match decode_request(&job) {
        Ok(req) => load_runs(ctx, &req).await.map(|runs| (req, runs)),
        Err(fin) => Err(fin),
    };
    let (req, runs) = match prepared {
        Ok(p) => p,
        Err(fin) => return finish(ctx, &job, owner, fin, started).await,
    };

    let cancel = CancelToken::new();
    if job.cancel_requested {
        cancel.cancel();
    }
    ctx.running.lock().unwrap_or_else(|e| e.into_inner()).insert(job.id.clone(), cancel.clone());
    let deadline = Instant::now() + Duration::from_secs_f64(ctx.config.job_time_limit_s);
    let (events, pump) = spawn_event_pump(ctx, &job.id, owner);
    let (heartbeat, lost) = spawn_heartbeat(ctx, &job.id, owner, cancel.clone());
    let outcome = solve_on_blocking_pool(req, runs, events, cancel, deadline).await;
    // Every event the solve emitted is stored (or given up on) before the outcome is.
    let _ = pump.await;
    heartbeat.abort();
    ctx.running.lock().unwrap_or_else(|e| e.into_inner()).remove(&job.id);

    if lost.load(Ordering::SeqCst) {
        tracing::warn!("lease lost; another worker or recovery owns the job now");
        return;
    }
    if let Some(fin) = outcome_to_finish(ctx, &job, owner, outcome, started).await {
        finish(ctx, &job, owner, fin, started).await;
    }
}

/// The job's execute request (validated at submission; a failure here is reported, not a panic).
fn decode_request(job: &JobRecord) -> Result<ExecuteRequest, Finish> {
    exec::decode_execute(&job.process_id, &job.request).map_err(|e| failed("invalid_request", e.to_string()))
}

/// The runs the request reads (none for inline problems); a run deleted since submission fails
/// the job.
async fn load_runs(ctx: &Ctx, req: &ExecuteRequest) -> Result<Option<LoadedRuns>, Finish> {
    if let exec::JobInputs::Survey(s) = &req.inputs {
        let survey = crate::survey::load(ctx, s).await.map_err(|(code, message)| failed(code, message))?;
        return Ok(Some(LoadedRuns { survey: Some(survey), ..LoadedRuns::default() }));
    }
    let exec::JobInputs::Run { run, map_run, .. } = &req.inputs else { return Ok(None) };
    let load = |id: &str, what: &str| {
        let (id, what) = (id.to_string(), what.to_string());
        async move {
            match ctx.store.get_run_data(&id).await {
                Ok(Some((_, r))) => Ok(r),
                Ok(None) => Err(failed("run_not_found", format!("{what} {id} no longer exists"))),
                Err(e) => Err(failed("store", e.to_string())),
            }
        }
    };
    let run = load(run, "run").await?;
    let map_run = match map_run {
        Some(m) => Some(load(m, "map run").await?),
        None => None,
    };
    Ok(Some(LoadedRuns { run, map_run, survey: None }))
}

/// The event pump: the one consumer of the solve's events, so the store's sequence order is the
/// publication order. Ends when every sender is dropped.
fn spawn_event_pump(ctx: &Arc<Ctx>, id: &str, owner: &str) -> (mpsc::UnboundedSender<Msg>, JoinHandle<()>) {
    let (tx, mut rx) = mpsc::unbounded_channel::<Msg>();
    let ctx = ctx.clone();
    let id = id.to_string();
    let owner = owner.to_string();
    let pump = tokio::spawn(async move {
        while let Some(m) = rx.recv().await {
            match m {
                Msg::Event(kind, data) => store_event(&ctx, &id, &kind, &data).await,
                Msg::Progress(p, msg) => {
                    // A later progress report supersedes this one: one try, counted if lost.
                    if let Err(e) = ctx.store.set_progress(&id, &owner, p, &msg).await {
                        metrics::counter!("sdpgd_progress_updates_lost_total").increment(1);
                        tracing::warn!(error = %e, "could not store progress (a later report supersedes it)");
                    }
                }
            }
        }
    });
    (tx, pump)
}

/// First pause between attempts to store an event, doubled up to [`EVENT_RETRY_MAX`].
const EVENT_RETRY_FIRST: Duration = Duration::from_millis(100);
const EVENT_RETRY_MAX: Duration = Duration::from_secs(2);
/// How long one event is retried before it is given up (and counted in
/// `sdpgd_events_lost_total`): longer than the outages the watch rides out
/// ([`crate::ops::WATCH_STORE_OUTAGE`]), so an event is not lost to a database restart.
pub const EVENT_RETRY_BUDGET: Duration = Duration::from_secs(60);

/// Store one event of the job and publish it to the watchers, retried while the store is
/// unavailable (the pump is the job's only event writer, so later events wait and the order is
/// kept). Given up after [`EVENT_RETRY_BUDGET`], or after one more try once the server is
/// shutting down; a lost event is logged as an error and counted, never silent.
async fn store_event(ctx: &Ctx, id: &str, kind: &str, data: &Value) {
    let started = Instant::now();
    let mut pause = EVENT_RETRY_FIRST;
    loop {
        match ctx.store.append_event(id, kind, data).await {
            Ok(Some(ev)) => return ctx.hub.publish(id, ev),
            Ok(None) => return,
            Err(e) => {
                let shutting_down = ctx.shutting_down.load(Ordering::SeqCst);
                if shutting_down || started.elapsed() + pause > EVENT_RETRY_BUDGET {
                    metrics::counter!("sdpgd_events_lost_total", "kind" => kind.to_string()).increment(1);
                    tracing::error!(error = %e, kind, waited_s = started.elapsed().as_secs_f64(), "giving up storing a job event");
                    return;
                }
                tracing::warn!(error = %e, kind, retry_in_ms = pause.as_millis() as u64, "could not store a job event; retrying");
            }
        }
        tokio::time::sleep(pause).await;
        pause = (pause * 2).min(EVENT_RETRY_MAX);
    }
}

/// The heartbeat: extends the lease every third of it and picks up cancellation from the store
/// (requests that reached other processes). Sets the returned flag (and cancels) when the
/// lease is lost.
fn spawn_heartbeat(ctx: &Arc<Ctx>, id: &str, owner: &str, cancel: CancelToken) -> (JoinHandle<()>, Arc<AtomicBool>) {
    let lost = Arc::new(AtomicBool::new(false));
    let ctx = ctx.clone();
    let id = id.to_string();
    let owner = owner.to_string();
    let flag = lost.clone();
    let period = Duration::from_secs_f64((ctx.config.lease_s / 3.0).max(0.1));
    let task = tokio::spawn(async move {
        loop {
            tokio::time::sleep(period).await;
            match ctx.store.heartbeat(&id, &owner, lease_ms(&ctx)).await {
                Ok(hb) => {
                    if hb.cancel_requested {
                        cancel.cancel();
                    }
                    if !hb.owned {
                        flag.store(true, Ordering::SeqCst);
                        cancel.cancel();
                        return;
                    }
                }
                Err(e) => tracing::warn!(error = %e, "heartbeat failed"),
            }
        }
    });
    (task, lost)
}

/// The first pause between two `progress` events of one (row, stage); each later pause is twice
/// the one before, so a stage that runs for T seconds emits at most about log2(T / 0.1 s) + 1
/// progress events (a 5 s stage 6, an hour 16), however many batches or iterations it reports.
const PROGRESS_FIRST_PAUSE: Duration = Duration::from_millis(100);

/// Whether a `progress` event of a (row, stage) is due now: the first always; afterwards when
/// the pause since the last one has passed, the pause doubling each time.
fn progress_due(last: Option<&(Instant, Duration)>, now: Instant) -> Option<(Instant, Duration)> {
    match last {
        None => Some((now, PROGRESS_FIRST_PAUSE)),
        Some(&(t, pause)) if now.duration_since(t) >= pause => Some((now, pause * 2)),
        Some(_) => None,
    }
}

/// Run the solve on the blocking pool, sending its events to the pump: `progress` per (row,
/// stage) with doubling pauses ([`progress_due`]: a number per job that grows with the log of
/// its duration, not with its batches), `row_result` also as the job's progress percentage.
async fn solve_on_blocking_pool(
    req: ExecuteRequest,
    runs: Option<LoadedRuns>,
    tx: mpsc::UnboundedSender<Msg>,
    cancel: CancelToken,
    deadline: Instant,
) -> Outcome {
    tokio::task::spawn_blocking(move || {
        let parts_total = Mutex::new(None::<usize>);
        let parts_done = AtomicUsize::new(0);
        let last_emit: Mutex<HashMap<(Option<usize>, Stage), (Instant, Duration)>> = Mutex::new(HashMap::new());
        let progress = |p: &ProgressEvent| {
            let key = (p.row, p.stage);
            let mut m = last_emit.lock().unwrap_or_else(|e| e.into_inner());
            if let Some(next) = progress_due(m.get(&key), Instant::now()) {
                m.insert(key, next);
                let cost = if p.cost.is_finite() { json!(p.cost) } else { Value::Null };
                let _ = tx.send(Msg::Event(
                    "progress".into(),
                    json!({"row": p.row, "stage": p.stage, "iteration": p.iteration, "cost": cost}),
                ));
            }
        };
        let event = |kind: &str, data: Value| {
            if kind == "row_result" {
                let done = parts_done.fetch_add(1, Ordering::SeqCst) + 1;
                let total = parts_total.lock().unwrap_or_else(|e| e.into_inner()).unwrap_or(0);
                if total > 0 {
                    let pct = ((done * 95) / total).min(95) as u8;
                    let _ = tx.send(Msg::Progress(pct, format!("{done} of {total} parts solved")));
                }
            }
            if kind == "_plan" {
                *parts_total.lock().unwrap_or_else(|e| e.into_inner()) = data.get("parts").and_then(|v| v.as_u64()).map(|v| v as usize);
                return;
            }
            let _ = tx.send(Msg::Event(kind.to_string(), data));
        };
        let hooks = JobHooks { progress: &progress, event: &event, cancel, deadline: Some(deadline) };
        exec::execute(&req, runs.as_ref(), &hooks)
    })
    .await
}

/// How the solve's outcome ends the job; `None` when it does not end here (re-queued at
/// shutdown, or the lease was lost before the result could be stored).
async fn outcome_to_finish(ctx: &Ctx, job: &JobRecord, owner: &str, outcome: Outcome, started: Instant) -> Option<Finish> {
    match outcome {
        Ok(Ok(doc)) => {
            // Renew the lease before the `completed` event: if another replica re-queued the job
            // meanwhile (lease expired while this one stalled), neither the event nor the result
            // is written from here; once renewed, the lease cannot expire for `lease_s`, far
            // longer than the event and the finish take, so each job logs one `completed`.
            match ctx.store.heartbeat(&job.id, owner, lease_ms(ctx)).await {
                Ok(hb) if !hb.owned => {
                    tracing::warn!("lease lost before storing the result; another worker or recovery owns the job now");
                    return None;
                }
                _ => {}
            }
            let summary = json!({
                "status": "successful",
                "method": job.process_id,
                "cost": doc.get("cost").cloned().unwrap_or(Value::Null),
                "stop_reason": doc.get("stop_reason").cloned().unwrap_or(Value::Null),
                "seconds": started.elapsed().as_secs_f64(),
                "attempts": job.attempts,
            });
            // The `completed` summary is stored with the result and the terminal status, in one
            // transaction: a kill between them cannot leave a `completed` job that re-runs.
            Some(Finish {
                status: JobStatus::Successful,
                message: "successful".into(),
                error: None,
                result: Some(doc),
                events: vec![("completed".into(), summary)],
            })
        }
        Ok(Err(f)) if f.code == "cancelled" => {
            if ctx.shutting_down.load(Ordering::SeqCst) && !user_cancelled(ctx, &job.id).await {
                match ctx.store.requeue(&job.id, owner, "re-queued at shutdown").await {
                    Ok(Some((_, ev))) => ctx.hub.publish(&job.id, ev),
                    Ok(None) => {}
                    Err(e) => tracing::warn!(error = %e, "re-queue failed"),
                }
                tracing::info!("job re-queued at shutdown");
                return None;
            }
            Some(Finish { status: JobStatus::Dismissed, message: "cancelled".into(), error: Some(f.info()), result: None, events: vec![] })
        }
        Ok(Err(f)) => Some(Finish { status: JobStatus::Failed, message: f.message.clone(), error: Some(f.info()), result: None, events: vec![] }),
        Err(join) => Some(failed("internal", format!("internal error: the solve task failed: {join}"))),
    }
}

async fn user_cancelled(ctx: &Ctx, id: &str) -> bool {
    matches!(ctx.store.get_job(id).await, Ok(Some(j)) if j.cancel_requested)
}

/// Store the job's outcome (only while the lease is ours), publish its events, record the
/// metrics.
async fn finish(ctx: &Ctx, job: &JobRecord, owner: &str, fin: Finish, started: Instant) {
    let status = fin.status;
    match store_finish(ctx, &job.id, owner, fin).await {
        Some(done) => {
            for ev in done.events {
                ctx.hub.publish(&job.id, ev);
            }
            ctx.hub.close(&job.id);
        }
        None => tracing::warn!("the outcome was not stored: the job is no longer ours (deleted, re-queued or recovered) or the server stopped"),
    }
    let n_t = job.request.pointer("/inputs/problem/measurements").and_then(|m| m.as_array()).map(|a| a.len()).unwrap_or(0);
    let secs = started.elapsed().as_secs_f64();
    metrics::histogram!("sdpgd_solve_duration_seconds", "method" => job.process_id.clone(), "size" => size_label(n_t), "status" => status.as_str())
        .record(secs);
    metrics::counter!("sdpgd_jobs_finished_total", "method" => job.process_id.clone(), "status" => status.as_str()).increment(1);
    tracing::info!(status = status.as_str(), seconds = secs, "job finished");
}

/// First pause between attempts to store a finish, doubled up to [`FINISH_RETRY_MAX`].
const FINISH_RETRY_FIRST: Duration = Duration::from_millis(100);
const FINISH_RETRY_MAX: Duration = Duration::from_secs(5);
/// Attempts left to store a finish once the server is shutting down.
const FINISH_TRIES_AT_SHUTDOWN: u32 = 3;

/// `store.finish`, retried while the store is unavailable: a solve that succeeded is not thrown
/// away because its result could not be written for a moment. Each retry first renews the
/// lease, and gives up when the lease is reported lost (another worker or recovery has the job).
/// Through an outage longer than the lease the job stays this worker's too: the lease expires
/// in the database, but this process's maintenance loop renews the leases held here before it
/// recovers expired ones ([`renew_held_leases`]), so once the store is back the job is renewed,
/// not re-queued, and the next retry lands (`server/tests/postgres.rs` and `durability.rs`
/// cut the store at this finish for over three leases). At shutdown it gives up after a few
/// tries; the job is then recovered at the next start.
async fn store_finish(ctx: &Ctx, id: &str, owner: &str, fin: Finish) -> Option<Finished> {
    let mut pause = FINISH_RETRY_FIRST;
    let mut tries_at_shutdown = 0;
    loop {
        match ctx.store.finish(id, owner, &fin).await {
            Ok(done) => return done,
            Err(e) => tracing::warn!(error = %e, retry_in_ms = pause.as_millis() as u64, "could not store the job's outcome; retrying"),
        }
        if ctx.shutting_down.load(Ordering::SeqCst) {
            tries_at_shutdown += 1;
            if tries_at_shutdown >= FINISH_TRIES_AT_SHUTDOWN {
                tracing::error!("giving up storing the outcome at shutdown; the job is recovered at the next start");
                return None;
            }
        }
        tokio::time::sleep(pause).await;
        pause = (pause * 2).min(FINISH_RETRY_MAX);
        if let Ok(hb) = ctx.store.heartbeat(id, owner, lease_ms(ctx)).await {
            if !hb.owned {
                return None;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{PROGRESS_FIRST_PAUSE, progress_due};
    use std::time::{Duration, Instant};

    /// Reports every millisecond for an hour of (simulated) time: the events stay few, the
    /// pauses double, and the first report always goes out.
    #[test]
    fn progress_events_grow_with_the_log_of_the_duration() {
        let t0 = Instant::now();
        let mut last = None;
        let mut emitted = vec![];
        for ms in 0..3_600_000u64 {
            let now = t0 + Duration::from_millis(ms);
            if let Some(next) = progress_due(last.as_ref(), now) {
                emitted.push(ms);
                last = Some(next);
            }
        }
        assert_eq!(emitted[0], 0);
        assert_eq!(emitted[1], PROGRESS_FIRST_PAUSE.as_millis() as u64);
        for w in emitted.windows(3) {
            assert_eq!(w[2] - w[1], 2 * (w[1] - w[0]), "pauses double: {emitted:?}");
        }
        // 0.1 s · (2^16 − 1) ≈ 1.8 h > 1 h: at most 16 events, plus the first
        assert!(emitted.len() <= 17, "{} events: {emitted:?}", emitted.len());
    }
}
