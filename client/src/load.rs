//! `sdpgd load`: drive a server with simulated jobs and measure it.
//!
//! A pool of runs (a map pass and a test pass per size in the mix) is uploaded first; then jobs
//! on them are submitted either **closed loop** (`concurrency` clients, each with its own
//! connection, submitting its next job when the last one ended) or **open loop** (submissions at
//! `rate` per second, at most `concurrency` in flight, one connection per job). Job `i` takes
//! size `i mod sizes` and process `(i / sizes) mod processes`, so a mix covers every pair.
//! Every loop is bounded by `jobs` and by `duration_s` (whichever ends first) and stops by itself.
//! Reported: throughput, p50/p90/p99/max of the submit latency (the execute call) and of the
//! completion latency (submit to terminal event, followed over SSE or WatchJob), the same per
//! process and size, error counts by kind, and the server's queue depth (jobs accepted, not yet
//! started) and running jobs sampled once a second over the same protocol (up to 1000 each).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use tokio::sync::Mutex;

use crate::api::{Api, ApiRefusal, Protocol};
use crate::jobs::{self, JobSpec};
use crate::sim::seabed::SeabedParams;
use crate::sim::sensors::SensorParams;
use crate::sim::{SimConfig, simulate};

/// Load-test options.
#[derive(Clone, Debug)]
pub struct LoadOptions {
    pub server: String,
    pub protocol: Protocol,
    /// Workers (closed loop) or the in-flight limit (open loop).
    pub concurrency: usize,
    /// Total jobs to submit.
    pub jobs: usize,
    /// Stop submitting after this many seconds.
    pub duration_s: f64,
    /// Open loop at this many submissions per second; `None` = closed loop.
    pub rate: Option<f64>,
    /// Run lengths in the mix, s (each job picks the next one round-robin).
    pub run_lengths: Vec<f64>,
    /// Processes in the mix (`sdpgd`, `smoother`, `sonar-slam`, `sonar-slam-prefiltered`).
    pub processes: Vec<String>,
    /// Problem sample rate, Hz.
    pub rate_hz: f64,
    /// Solve only the first N samples of each run (`horizon: truncate`); e.g. 100 for the
    /// thesis-size job.
    pub max_steps: Option<usize>,
    pub quiet: bool,
    /// Bearer token the server requires (`SDPGD_AUTH_TOKEN`), if any.
    pub token: Option<String>,
}

impl LoadOptions {
    /// A connection to the server with these options' protocol and token.
    pub async fn connect(&self) -> anyhow::Result<Api> {
        Api::connect_with_token(&self.server, self.protocol, self.token.as_deref()).await
    }
}

impl Default for LoadOptions {
    /// Closed loop, 2 clients, 10 thesis-size `sdpgd` jobs (a 55 s run cut to 100 samples at
    /// 2 Hz, rows x, y, depth) over REST on `http://127.0.0.1:8080`, at most 300 s.
    fn default() -> Self {
        LoadOptions {
            server: "http://127.0.0.1:8080".into(),
            protocol: Protocol::Rest,
            concurrency: 2,
            jobs: 10,
            duration_s: 300.0,
            rate: None,
            run_lengths: vec![55.0],
            processes: vec!["sdpgd".into()],
            rate_hz: 2.0,
            max_steps: Some(100),
            quiet: true,
            token: None,
        }
    }
}

/// Latency percentiles, s.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Percentiles {
    pub n: usize,
    pub p50: Option<f64>,
    pub p90: Option<f64>,
    pub p99: Option<f64>,
    pub max: Option<f64>,
    pub mean: Option<f64>,
}

/// Nearest-rank percentiles of `v`.
pub fn percentiles(v: &[f64]) -> Percentiles {
    let mut s: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap());
    if s.is_empty() {
        return Percentiles::default();
    }
    let rank = |p: f64| s[((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
    Percentiles {
        n: s.len(),
        p50: Some(rank(0.5)),
        p90: Some(rank(0.9)),
        p99: Some(rank(0.99)),
        max: s.last().copied(),
        mean: Some(s.iter().sum::<f64>() / s.len() as f64),
    }
}

/// The load-test report.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LoadReport {
    pub protocol: String,
    pub mode: String,
    pub concurrency: usize,
    pub submitted: usize,
    pub succeeded: usize,
    pub wall_s: f64,
    /// Successful jobs per second of wall time.
    pub throughput_per_s: f64,
    pub submit_latency_s: Percentiles,
    pub completion_latency_s: Percentiles,
    pub errors: BTreeMap<String, usize>,
    /// (seconds since start, jobs accepted but not started) samples.
    pub queue_depth: Vec<(f64, usize)>,
    /// (seconds since start, jobs running) samples.
    #[serde(default)]
    pub running: Vec<(f64, usize)>,
    /// Completion latency per `process/length s` of the mix.
    #[serde(default)]
    pub completion_by_kind: BTreeMap<String, Percentiles>,
    /// The mix: processes, run lengths (s), sample rate (Hz), max steps.
    #[serde(default)]
    pub processes: Vec<String>,
    #[serde(default)]
    pub run_lengths: Vec<f64>,
    #[serde(default)]
    pub rate_hz: f64,
    #[serde(default)]
    pub max_steps: Option<usize>,
}

#[derive(Default)]
struct Tally {
    submit: Vec<f64>,
    complete: Vec<f64>,
    by_kind: BTreeMap<String, Vec<f64>>,
    errors: BTreeMap<String, usize>,
    succeeded: usize,
}

/// One entry of the pool: a test run, the map run over the same seabed, and its length.
struct PoolRun {
    test: String,
    map: String,
    length_s: f64,
}

fn error_kind(e: &anyhow::Error) -> String {
    if let Some(r) = e.downcast_ref::<ApiRefusal>() {
        return format!("refused_{}", r.status);
    }
    let s = format!("{e:#}");
    if s.contains("ended failed") {
        "job_failed".into()
    } else if s.contains("ended dismissed") {
        "job_dismissed".into()
    } else {
        "transport".into()
    }
}

/// Submit job `i` of the mix on `api` and follow it to its end, tallying the latencies.
async fn one_job(api: &mut Api, opts: &LoadOptions, pool: &[PoolRun], i: usize, tally: &Mutex<Tally>) {
    let run = &pool[i % pool.len()];
    let process = &opts.processes[(i / pool.len()) % opts.processes.len()];
    let kind = format!("{process}/{}s", run.length_s);
    let result = async {
        let spec = JobSpec {
            rate_hz: Some(opts.rate_hz),
            horizon: opts.max_steps.map(|n| serde_json::json!({"mode": "truncate", "max_steps": n})),
            ..Default::default()
        };
        let map = if process.starts_with("sonar-slam") { Some(run.map.as_str()) } else { None };
        let body = jobs::execute_body(&run.test, map, &spec);
        let t0 = Instant::now();
        let st = api.execute(process, &body, None).await?;
        let t_submit = t0.elapsed().as_secs_f64();
        tally.lock().await.submit.push(t_submit);
        let job = st.get("jobID").and_then(|v| v.as_str()).unwrap_or_default().to_string();
        jobs::follow(api, &job, true).await?;
        Ok::<f64, anyhow::Error>(t0.elapsed().as_secs_f64())
    }
    .await;
    let mut t = tally.lock().await;
    match result {
        Ok(c) => {
            t.complete.push(c);
            t.by_kind.entry(kind).or_default().push(c);
            t.succeeded += 1;
        }
        Err(e) => *t.errors.entry(error_kind(&e)).or_default() += 1,
    }
}

/// Jobs in `status` on the server (at most 1000), over `protocol`.
/// Run the load test.
pub async fn run_load(opts: &LoadOptions) -> anyhow::Result<LoadReport> {
    if opts.concurrency == 0 || opts.concurrency > 1024 {
        anyhow::bail!("concurrency: must be 1..=1024");
    }
    if opts.jobs == 0 || opts.jobs > 100_000 {
        anyhow::bail!("jobs: must be 1..=100000");
    }
    if !(opts.duration_s.is_finite() && opts.duration_s > 0.0) {
        anyhow::bail!("duration: must be a positive number of seconds");
    }
    if let Some(r) = opts.rate {
        if !(r.is_finite() && r > 0.0) {
            anyhow::bail!("rate: must be a positive number of jobs per second");
        }
    }
    if opts.run_lengths.is_empty() || opts.run_lengths.iter().any(|l| !(l.is_finite() && *l >= 5.0 && *l <= 3600.0)) {
        anyhow::bail!("mix: run lengths must be 5..=3600 s");
    }
    if opts.processes.is_empty() {
        anyhow::bail!("processes: name at least one process");
    }
    if let Some(p) = opts.processes.iter().find(|p| !sdpgd_server::model::PROCESSES.contains(&p.as_str())) {
        anyhow::bail!("processes: unknown process `{p}`; expected one of {}", sdpgd_server::model::PROCESSES.join(", "));
    }
    if !(opts.rate_hz.is_finite() && opts.rate_hz > 0.0) {
        anyhow::bail!("rate_hz: must be a positive rate in Hz");
    }
    if opts.max_steps == Some(0) {
        anyhow::bail!("max_steps: must be at least 1");
    }
    // The pool of runs: a map pass and a test pass over one seabed per size.
    let mut api = opts.connect().await?;
    let mut pool = Vec::new();
    for (i, len) in opts.run_lengths.iter().enumerate() {
        let cfg = |seed: u64, name: &str| SimConfig {
            seed,
            duration: *len,
            name: Some(format!("load-{name}-{len}s")),
            seabed: SeabedParams { distortion: 4, seed: 7, ..Default::default() },
            sensors: SensorParams { range_std: 0.1, ..Default::default() },
            ..Default::default()
        };
        let test = simulate(&cfg(100 + 2 * i as u64, "test"))?;
        let map = simulate(&cfg(101 + 2 * i as u64, "map"))?;
        pool.push(PoolRun { test: jobs::upload(&mut api, &test.run).await?, map: jobs::upload(&mut api, &map.run).await?, length_s: *len });
    }
    let tally = Arc::new(Mutex::new(Tally::default()));
    let bar = if opts.quiet { ProgressBar::hidden() } else { ProgressBar::new(opts.jobs as u64) };
    bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} jobs {msg}").unwrap_or_else(|_| ProgressStyle::default_bar()));
    let start = Instant::now();
    let deadline = start + Duration::from_secs_f64(opts.duration_s);
    let next = Arc::new(AtomicUsize::new(0));
    let opts_arc = Arc::new(opts.clone());
    let pool = Arc::new(pool);

    // Queue-depth sampler, once a second until the drain ends.
    let depth = Arc::new(Mutex::new(Vec::new()));
    let running = Arc::new(Mutex::new(Vec::new()));
    let (stop_tx, mut stop_rx) = tokio::sync::watch::channel(false);
    let sampler = {
        let (opts, depth, running) = (opts.clone(), depth.clone(), running.clone());
        tokio::spawn(async move {
            // Its own connection; a sample that fails is skipped.
            let mut api = opts.connect().await.ok();
            loop {
                let t = start.elapsed().as_secs_f64();
                if let Some(api) = api.as_mut() {
                    if let Ok(n) = api.count_jobs("accepted").await {
                        depth.lock().await.push((t, n));
                    }
                    if let Ok(n) = api.count_jobs("running").await {
                        running.lock().await.push((t, n));
                    }
                } else {
                    api = opts.connect().await.ok();
                }
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs(1)) => {}
                    _ = stop_rx.changed() => return,
                }
            }
        })
    };

    let mut handles = Vec::new();
    match opts.rate {
        None => {
            for _ in 0..opts.concurrency {
                let (next, tally, opts, pool, bar) = (next.clone(), tally.clone(), opts_arc.clone(), pool.clone(), bar.clone());
                handles.push(tokio::spawn(async move {
                    // One client: one connection for all its jobs.
                    let mut api = match opts.connect().await {
                        Ok(a) => a,
                        Err(_) => {
                            *tally.lock().await.errors.entry("connect".into()).or_default() += 1;
                            return;
                        }
                    };
                    loop {
                        let i = next.fetch_add(1, Ordering::SeqCst);
                        if i >= opts.jobs || Instant::now() >= deadline {
                            return;
                        }
                        one_job(&mut api, &opts, &pool, i, &tally).await;
                        bar.inc(1);
                    }
                }));
            }
        }
        Some(rate) => {
            let sem = Arc::new(tokio::sync::Semaphore::new(opts.concurrency));
            let period = Duration::from_secs_f64(1.0 / rate);
            let mut tick = tokio::time::interval(period);
            for i in 0..opts.jobs {
                tick.tick().await;
                if Instant::now() >= deadline {
                    break;
                }
                let Ok(permit) = sem.clone().try_acquire_owned() else {
                    *tally.lock().await.errors.entry("client_in_flight_limit".into()).or_default() += 1;
                    continue;
                };
                let (tally, opts, pool, bar) = (tally.clone(), opts_arc.clone(), pool.clone(), bar.clone());
                next.fetch_add(1, Ordering::SeqCst);
                handles.push(tokio::spawn(async move {
                    match opts.connect().await {
                        Ok(mut api) => one_job(&mut api, &opts, &pool, i, &tally).await,
                        Err(_) => *tally.lock().await.errors.entry("connect".into()).or_default() += 1,
                    }
                    bar.inc(1);
                    drop(permit);
                }));
            }
        }
    }
    for h in handles {
        let _ = h.await;
    }
    let _ = stop_tx.send(true);
    let _ = sampler.await;
    bar.finish_and_clear();
    let wall = start.elapsed().as_secs_f64();
    let t = tally.lock().await;
    let submitted = next.load(Ordering::SeqCst).min(opts.jobs);
    Ok(LoadReport {
        protocol: format!("{:?}", opts.protocol).to_lowercase(),
        mode: match opts.rate {
            None => "closed".into(),
            Some(r) => format!("open@{r}/s"),
        },
        concurrency: opts.concurrency,
        submitted,
        succeeded: t.succeeded,
        wall_s: wall,
        throughput_per_s: t.succeeded as f64 / wall,
        submit_latency_s: percentiles(&t.submit),
        completion_latency_s: percentiles(&t.complete),
        errors: t.errors.clone(),
        queue_depth: depth.lock().await.clone(),
        running: running.lock().await.clone(),
        completion_by_kind: t.by_kind.iter().map(|(k, v)| (k.clone(), percentiles(v))).collect(),
        processes: opts.processes.clone(),
        run_lengths: opts.run_lengths.clone(),
        rate_hz: opts.rate_hz,
        max_steps: opts.max_steps,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(|x| x as f64).collect();
        let p = percentiles(&v);
        assert_eq!((p.p50, p.p90, p.p99, p.max), (Some(50.0), Some(90.0), Some(99.0), Some(100.0)));
        assert_eq!(percentiles(&[]).n, 0);
        let p = percentiles(&[3.0, f64::NAN, 1.0]);
        assert_eq!((p.n, p.p50, p.max), (2, Some(1.0), Some(3.0)));
    }
}
