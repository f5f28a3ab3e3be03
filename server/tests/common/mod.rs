//! Test helpers: an in-process server on port 0, small problems, an SSE reader.
#![allow(dead_code)]

pub mod straight;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::StreamExt;
use sdpgd_proto::v1 as pb;
use sdpgd_server::Config;
use sdpgd_server::store::JobStore;
use serde_json::{Value, json};

/// A server running in this process.
pub struct TestServer {
    pub http: String,
    pub grpc: String,
    pub dir: tempfile::TempDir,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    handle: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
}

impl TestServer {
    /// Start with the embedded store in a fresh temp dir; `tune` adjusts the config.
    pub async fn start(tune: impl FnOnce(&mut Config)) -> TestServer {
        Self::start_with_store(tune, |store| store).await
    }

    /// As [`TestServer::start`], on the store `wrap` makes of the embedded one (a fault injector).
    pub async fn start_with_store(tune: impl FnOnce(&mut Config), wrap: impl FnOnce(Arc<dyn JobStore>) -> Arc<dyn JobStore>) -> TestServer {
        let dir = tempfile::tempdir().expect("temp dir");
        let mut cfg = Config::embedded(dir.path().to_path_buf());
        cfg.workers = 2;
        cfg.lease_s = 3.0;
        cfg.shutdown_grace_s = 5.0;
        tune(&mut cfg);
        let store = wrap(sdpgd_server::open_store(&cfg).await.expect("open the store"));
        let http = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let http_addr = format!("http://{}", http.local_addr().unwrap());
        let grpc_addr = format!("http://{}", grpc.local_addr().unwrap());
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let handle = tokio::spawn(sdpgd_server::serve_store(cfg, store, http, grpc, async move {
            let _ = rx.await;
        }));
        let s = TestServer { http: http_addr, grpc: grpc_addr, dir, stop: Some(tx), handle: Some(handle) };
        s.wait_ready().await;
        s
    }

    async fn wait_ready(&self) {
        let c = reqwest::Client::new();
        let t0 = Instant::now();
        loop {
            if let Ok(r) = c.get(format!("{}/readyz", self.http)).send().await {
                if r.status() == 200 {
                    return;
                }
            }
            assert!(t0.elapsed() < Duration::from_secs(20), "server not ready");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    pub async fn grpc_client(&self) -> pb::sdpgd_client::SdpgdClient<tonic::transport::Channel> {
        pb::sdpgd_client::SdpgdClient::connect(self.grpc.clone()).await.expect("grpc connect").max_decoding_message_size(usize::MAX)
    }

    /// Stop gracefully and wait.
    pub async fn stop(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(h) = self.handle.take() {
            let _ = tokio::time::timeout(Duration::from_secs(30), h).await;
        }
    }
}

/// The structured-form JSON of the synthetic example (n_x = 3, n_y = 2) over `n_t` steps.
pub fn synthetic_problem(seed: u64, n_t: usize) -> Value {
    let (p, _) = estimator::testing::synthetic_example(seed, n_t);
    estimator::format::problem_to_structured_json(&p).expect("structured json")
}

/// A random problem (independent covariance, random-walk prior) as structured JSON.
pub fn random_problem(seed: u64, n_t: usize, n_x: usize, n_y: usize) -> Value {
    let spec = estimator::testing::RandomProblemSpec { n_t, n_x, n_y, ..Default::default() };
    let p = estimator::testing::random_problem(seed, spec);
    estimator::format::problem_to_structured_json(&p).expect("structured json")
}

/// Settings that keep a test solve small: batched SDP, no posterior.
pub fn quick_settings() -> Value {
    json!({"warm_start": {"kind": "sdp_batched", "batch_size": 5}, "posterior": false})
}

/// POST an execute request; returns (status, headers, body).
pub async fn submit(http: &str, process: &str, body: &Value, key: Option<&str>) -> (u16, reqwest::header::HeaderMap, Value) {
    let c = reqwest::Client::new();
    let mut r = c.post(format!("{http}/processes/{process}/execution")).json(body);
    if let Some(k) = key {
        r = r.header("Idempotency-Key", k);
    }
    let resp = r.send().await.expect("submit");
    let status = resp.status().as_u16();
    let headers = resp.headers().clone();
    let body = resp.json::<Value>().await.unwrap_or(Value::Null);
    (status, headers, body)
}

pub async fn get_json(url: &str) -> (u16, Value) {
    let resp = reqwest::get(url).await.expect("get");
    let s = resp.status().as_u16();
    (s, resp.json::<Value>().await.unwrap_or(Value::Null))
}

/// Poll a job until it runs; panic if it is anything but queued or running on the way (a job
/// that ended first took the test's premise with it) or after `timeout`.
pub async fn wait_running(http: &str, job: &str, timeout: Duration) -> Value {
    let t0 = Instant::now();
    loop {
        let (_, j) = get_json(&format!("{http}/jobs/{job}")).await;
        if j["status"] == "running" {
            return j;
        }
        assert_eq!(j["status"], "accepted", "job {job} ended before the test could act on it while running: {j}");
        assert!(t0.elapsed() < timeout, "job {job} not running after {timeout:?}: {j}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Poll a job until it is terminal (or panic after `timeout`).
pub async fn wait_terminal(http: &str, job: &str, timeout: Duration) -> Value {
    let t0 = Instant::now();
    loop {
        let (s, v) = get_json(&format!("{http}/jobs/{job}")).await;
        assert_eq!(s, 200, "job {job}: {v}");
        if matches!(v["status"].as_str(), Some("successful" | "failed" | "dismissed")) {
            return v;
        }
        assert!(t0.elapsed() < timeout, "job {job} not finished after {timeout:?}: {v}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// One SSE block (the lines between blank lines) as an event; `None` for a block without an
/// `id:` (comments, keep-alives).
pub fn parse_sse_block(block: &str) -> Option<Sse> {
    let (mut id, mut event, mut data) = (None, String::new(), String::new());
    for line in block.lines() {
        if let Some(v) = line.strip_prefix("id:") {
            id = v.trim().parse().ok();
        } else if let Some(v) = line.strip_prefix("event:") {
            event = v.trim().to_string();
        } else if let Some(v) = line.strip_prefix("data:") {
            data.push_str(v.trim_start());
        }
    }
    Some(Sse { id: id?, event, data: serde_json::from_str(&data).expect("sse data json") })
}

/// One SSE event.
#[derive(Clone, Debug, PartialEq)]
pub struct Sse {
    pub id: u64,
    pub event: String,
    pub data: Value,
}

/// Read SSE events until the stream ends (the server ends it after the terminal event).
pub async fn read_sse(url: &str, last_event_id: Option<u64>, timeout: Duration) -> Vec<Sse> {
    let c = reqwest::Client::new();
    let mut r = c.get(url);
    if let Some(id) = last_event_id {
        r = r.header("Last-Event-ID", id.to_string());
    }
    let resp = r.send().await.expect("sse");
    assert_eq!(resp.status(), 200);
    let mut stream = resp.bytes_stream();
    let mut buf = String::new();
    let mut out = Vec::new();
    let deadline = Instant::now() + timeout;
    loop {
        let next = tokio::time::timeout_at(deadline.into(), stream.next()).await.expect("sse timed out");
        let Some(chunk) = next else { break };
        buf.push_str(&String::from_utf8_lossy(&chunk.expect("chunk")));
        while let Some(pos) = buf.find("\n\n") {
            let block: String = buf[..pos].to_string();
            buf.drain(..pos + 2);
            out.extend(parse_sse_block(&block));
        }
    }
    out
}

/// The result JSON without wall-clock fields (timings differ between two runs of one job).
pub fn without_timings(v: &Value) -> Value {
    match v {
        Value::Object(m) => Value::Object(
            m.iter()
                .filter(|(k, _)| !matches!(k.as_str(), "timings" | "timings_s" | "solve_time_s" | "seconds" | "time_s" | "gd_s" | "warm_start_s"))
                .map(|(k, v)| (k.clone(), without_timings(v)))
                .collect(),
        ),
        Value::Array(a) => Value::Array(a.iter().map(without_timings).collect()),
        other => other.clone(),
    }
}

/// The `sdpgd-server` binary as a separate process on the embedded store in `dir` (ports 0, one
/// worker, `RUST_LOG=warn`, plus `env`); killed when dropped.
pub struct ServerProcess {
    pub child: Child,
    pub http: String,
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Start [`ServerProcess`]; returns once it has printed its addresses.
pub fn spawn_server(dir: &Path, env: &[(&str, &str)]) -> ServerProcess {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_sdpgd-server"));
    cmd.arg("serve")
        .env("SDPGD_DATA_DIR", dir)
        .env("SDPGD_HTTP_ADDR", "127.0.0.1:0")
        .env("SDPGD_GRPC_ADDR", "127.0.0.1:0")
        .env("SDPGD_WORKERS", "1")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("start sdpgd-server");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).expect("address line");
    let addrs: Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("bad address line {line:?}: {e}"));
    ServerProcess { child, http: format!("http://{}", addrs["http"].as_str().unwrap()) }
}

/// Read the job event stream at `url` until an event of kind `kind` arrives; panics if the stream
/// ends first or `timeout` passes.
pub async fn watch_until(url: &str, kind: &str, timeout: Duration) {
    let resp = reqwest::get(url).await.expect("sse");
    assert_eq!(resp.status(), 200, "{url}");
    let mut stream = resp.bytes_stream();
    let (mut buf, deadline) = (String::new(), Instant::now() + timeout);
    loop {
        let chunk = tokio::time::timeout_at(deadline.into(), stream.next()).await.unwrap_or_else(|_| panic!("no `{kind}` event in time"));
        buf.push_str(&String::from_utf8_lossy(&chunk.unwrap_or_else(|| panic!("stream ended before `{kind}`")).expect("chunk")));
        while let Some(pos) = buf.find("\n\n") {
            let block: String = buf.drain(..pos + 2).collect();
            if parse_sse_block(&block).is_some_and(|e| e.event == kind) {
                return;
            }
        }
    }
}

/// Each job of `ids` (killed or cut off from its store after its solve, then recovered) is
/// successful with its result after one attempt.
pub async fn assert_successful_after_one_attempt(http: &str, ids: &[String]) {
    for id in ids {
        let done = wait_terminal(http, id, Duration::from_secs(60)).await;
        assert_eq!(done["status"], "successful", "{done}");
        assert_eq!(done["attempts"], 1, "a job that had solved ran again: {done}");
        let (st, r) = get_json(&format!("{http}/jobs/{id}/results")).await;
        assert_eq!(st, 200, "{r}");
    }
}

/// Each job's stored log has one `completed`, one terminal event, and the statuses accepted,
/// running, successful: it finished exactly once.
pub async fn assert_finished_exactly_once(store: &dyn sdpgd_server::store::JobStore, ids: &[String]) {
    for id in ids {
        let evs = store.list_events(id, 0).await.unwrap();
        let count = |kind: &str| evs.iter().filter(|e| e.kind == kind).count();
        assert_eq!(count("completed"), 1, "job {id}: {evs:?}");
        assert_eq!(evs.iter().filter(|e| e.is_terminal()).count(), 1, "job {id}: {evs:?}");
        let statuses: Vec<&str> = evs.iter().filter(|e| e.kind == "status").map(|e| e.data["status"].as_str().unwrap()).collect();
        assert_eq!(statuses, ["accepted", "running", "successful"], "job {id}");
    }
}
