//! A client of the sdpgd service over REST (reqwest, SSE) or gRPC (tonic), behind one type.
//!
//! Job statuses come back as the REST status-info JSON in both cases (gRPC `JobStatus` messages
//! are converted: `jobID`, `processID`, `status`, `message`, `progress`, `attempts`, `error`),
//! and events as the service's [`JobEvent`].

use anyhow::{Context, anyhow, bail};
use futures::StreamExt;
use sdpgd_proto::v1 as pb;
use sdpgd_proto::v1::sdpgd_client::SdpgdClient;
use sdpgd_server::model::JobEvent;
use sdpgd_server::runs::Run;
use serde_json::{Value, json};

/// Transport to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Protocol {
    Rest,
    Grpc,
}

/// Adds `authorization: Bearer <token>` to every gRPC request when a token is set (the
/// service's `SDPGD_AUTH_TOKEN`).
#[derive(Clone)]
pub struct Bearer(Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for Bearer {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

type GrpcClient = SdpgdClient<tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Bearer>>;

enum Inner {
    Rest { base: String, http: reqwest::Client },
    Grpc { client: GrpcClient },
}

/// A connection to one server.
pub struct Api {
    inner: Inner,
}

/// A request the server refused, with the HTTP status (or gRPC code) and the server's detail.
#[derive(Debug, thiserror::Error)]
#[error("{operation}: {status}: {detail}")]
pub struct ApiRefusal {
    pub operation: String,
    /// HTTP status, or the gRPC code's name.
    pub status: String,
    pub detail: String,
    /// The offending field, when the server names it.
    pub field: Option<String>,
    /// `Retry-After`, s, when the queue is full.
    pub retry_after_s: Option<f64>,
}

/// Hand a watched event on unless it was seen already; whether it is the terminal one.
fn deliver(ev: JobEvent, last: &mut u64, on_event: &mut impl FnMut(&JobEvent)) -> bool {
    if ev.sequence > *last {
        *last = ev.sequence;
        on_event(&ev);
    }
    ev.is_terminal()
}

/// How [`Api::watch_with`] reconnects through an outage.
#[derive(Clone, Debug)]
pub struct WatchPolicy {
    /// The longest outage (server unreachable or unavailable) a watch waits through.
    pub outage_deadline: std::time::Duration,
    /// First pause before reconnecting, doubled after each failed try up to `max_pause`.
    pub first_pause: std::time::Duration,
    pub max_pause: std::time::Duration,
}

impl Default for WatchPolicy {
    fn default() -> Self {
        WatchPolicy {
            outage_deadline: std::time::Duration::from_secs(600),
            first_pause: std::time::Duration::from_millis(200),
            max_pause: std::time::Duration::from_secs(5),
        }
    }
}

/// Whether a failed call is worth retrying: the server unreachable (connection refused, reset,
/// timed out) or answering that it is unavailable for now.
pub fn is_transient(e: &anyhow::Error) -> bool {
    if let Some(r) = e.downcast_ref::<ApiRefusal>() {
        return matches!(r.status.as_str(), "502" | "503" | "504" | "Unavailable" | "DeadlineExceeded");
    }
    e.chain().any(|c| c.downcast_ref::<reqwest::Error>().is_some_and(|r| r.is_connect() || r.is_timeout() || r.is_request() || r.is_body()))
}

fn state_name(s: i32) -> &'static str {
    match pb::JobState::try_from(s).unwrap_or(pb::JobState::Unspecified) {
        pb::JobState::Accepted => "accepted",
        pb::JobState::Running => "running",
        pb::JobState::Successful => "successful",
        pb::JobState::Failed => "failed",
        pb::JobState::Dismissed => "dismissed",
        pb::JobState::Unspecified => "unspecified",
    }
}

fn status_json(s: &pb::JobStatus) -> Value {
    json!({
        "jobID": s.job_id,
        "processID": s.process_id,
        "status": state_name(s.status),
        "message": s.message,
        "created": s.created,
        "started": s.started,
        "finished": s.finished,
        "updated": s.updated,
        "progress": s.progress,
        "attempts": s.attempts,
        "error": s.error.as_ref().map(|e| json!({"message": e.message, "code": e.code, "type": e.r#type, "link": e.link})),
    })
}

fn grpc_refusal(operation: &str, s: tonic::Status) -> anyhow::Error {
    let meta = |k: &str| s.metadata().get(k).and_then(|v| v.to_str().ok()).map(|v| v.to_string());
    anyhow!(ApiRefusal {
        operation: operation.into(),
        status: format!("{:?}", s.code()),
        detail: s.message().to_string(),
        field: meta("x-field"),
        retry_after_s: meta("retry-after").and_then(|v| v.parse().ok()),
    })
}

async fn rest_check(operation: &str, resp: reqwest::Response) -> anyhow::Result<Value> {
    let status = resp.status();
    let retry = resp.headers().get("retry-after").and_then(|v| v.to_str().ok()).and_then(|v| v.parse::<f64>().ok());
    let body = resp.bytes().await.with_context(|| format!("{operation}: reading the reply"))?;
    let v: Value = if body.is_empty() { Value::Null } else { serde_json::from_slice(&body).unwrap_or_else(|_| Value::String(String::from_utf8_lossy(&body).into_owned())) };
    if status.is_success() {
        return Ok(v);
    }
    Err(anyhow!(ApiRefusal {
        operation: operation.into(),
        status: status.as_u16().to_string(),
        detail: v.get("detail").and_then(|d| d.as_str()).map(str::to_string).unwrap_or_else(|| v.to_string()),
        field: v.get("field").and_then(|d| d.as_str()).map(str::to_string),
        retry_after_s: retry,
    }))
}

/// One SSE block (lines up to a blank line) as a job event: `id:` is the sequence, `event:`
/// the type, `data:` the event's data (or, from servers that send it, the whole
/// `{"sequence", "type", "time", "data"}` envelope). `None` for a comment / keep-alive block.
pub fn parse_sse_block(block: &str) -> anyhow::Result<Option<JobEvent>> {
    let mut id = None;
    let mut kind = None;
    let mut data = Vec::new();
    for line in block.lines() {
        let (field, value) = match line.split_once(':') {
            Some((f, v)) => (f, v.strip_prefix(' ').unwrap_or(v)),
            None => (line, ""),
        };
        match field {
            "id" => id = value.trim().parse::<u64>().ok(),
            "event" => kind = Some(value.to_string()),
            "data" => data.push(value),
            _ => {}
        }
    }
    if data.is_empty() {
        return Ok(None);
    }
    let text = data.join("\n");
    let v: Value = serde_json::from_str(&text).with_context(|| format!("SSE event data is not JSON: {text}"))?;
    if let (Some(seq), Some(k), Some(d)) = (v.get("sequence").and_then(|s| s.as_u64()), v.get("type").and_then(|s| s.as_str()), v.get("data")) {
        if id.is_none() || id == Some(seq) {
            return Ok(Some(JobEvent { sequence: seq, kind: k.to_string(), data: d.clone(), time: v.get("time").and_then(|t| t.as_str()).unwrap_or("").to_string() }));
        }
    }
    let sequence = id.ok_or_else(|| anyhow!("SSE event without an `id:` line: {block}"))?;
    Ok(Some(JobEvent { sequence, kind: kind.unwrap_or_else(|| "message".into()), data: v, time: String::new() }))
}

/// Whether an SSE block is the server's `interrupted` event (no `id:`; the stream ends after it
/// and the watch resumes after the last job event).
pub fn is_interruption(block: &str) -> bool {
    block.lines().any(|l| matches!(l.split_once(':'), Some(("event", v)) if v.trim() == "interrupted"))
}

impl Api {
    /// Connect to `url` (`http://host:port`) with `protocol`, without a token.
    pub async fn connect(url: &str, protocol: Protocol) -> anyhow::Result<Api> {
        Api::connect_with_token(url, protocol, None).await
    }

    /// Connect to `url` with `protocol`, sending `token` as a bearer token on every request
    /// (REST `Authorization: Bearer …`, gRPC `authorization` metadata) when given.
    pub async fn connect_with_token(url: &str, protocol: Protocol, token: Option<&str>) -> anyhow::Result<Api> {
        let url = url.trim_end_matches('/').to_string();
        let bearer = token.map(|t| format!("Bearer {t}"));
        let inner = match protocol {
            Protocol::Rest => {
                let mut headers = reqwest::header::HeaderMap::new();
                if let Some(b) = &bearer {
                    let mut v = reqwest::header::HeaderValue::from_str(b).map_err(|_| anyhow!("token: not a valid HTTP header value"))?;
                    v.set_sensitive(true);
                    headers.insert(reqwest::header::AUTHORIZATION, v);
                }
                Inner::Rest {
                    base: url,
                    http: reqwest::Client::builder().connect_timeout(std::time::Duration::from_secs(5)).default_headers(headers).build()?,
                }
            }
            Protocol::Grpc => {
                let value = match &bearer {
                    Some(b) => Some(b.parse().map_err(|_| anyhow!("token: not a valid gRPC metadata value"))?),
                    None => None,
                };
                let channel = tonic::transport::Endpoint::from_shared(url.clone())
                    .with_context(|| format!("{url}: not a server address"))?
                    .connect()
                    .await
                    .with_context(|| format!("connecting to the gRPC server at {url}"))?;
                let client = SdpgdClient::with_interceptor(channel, Bearer(value));
                Inner::Grpc { client: client.max_decoding_message_size(256 << 20).max_encoding_message_size(256 << 20) }
            }
        };
        Ok(Api { inner })
    }

    /// Number of jobs with `status` (`accepted`, `running`, …), up to 1000.
    pub async fn count_jobs(&mut self, status: &str) -> anyhow::Result<usize> {
        match &mut self.inner {
            Inner::Rest { base, http } => {
                let resp = http.get(format!("{base}/jobs?status={status}&limit=1000")).send().await.context("GET /jobs")?;
                let v = rest_check("GET /jobs", resp).await?;
                Ok(v.get("jobs").and_then(|j| j.as_array()).map(|a| a.len()).unwrap_or(0))
            }
            Inner::Grpc { client } => {
                let r = client
                    .list_jobs(pb::ListJobsRequest { status: status.into(), limit: 1000, ..Default::default() })
                    .await
                    .map_err(|s| grpc_refusal("ListJobs", s))?;
                Ok(r.into_inner().jobs.len())
            }
        }
    }

    /// Create a closed run; returns the run summary (`id`, `name`, `status`, `samples`, ...).
    pub async fn create_run(&mut self, run: &Run) -> anyhow::Result<Value> {
        match &mut self.inner {
            Inner::Rest { base, http } => {
                let resp = http.post(format!("{base}/runs")).json(run).send().await.context("POST /runs")?;
                rest_check("POST /runs", resp).await
            }
            Inner::Grpc { client } => {
                let r = client
                    .create_run(pb::CreateRunRequest { run_json: serde_json::to_string(run)?, open: false })
                    .await
                    .map_err(|s| grpc_refusal("CreateRun", s))?
                    .into_inner();
                Ok(json!({"id": r.id, "name": r.name, "status": r.status, "samples": r.samples}))
            }
        }
    }

    /// Store a vehicle model with run `run_id` (`PUT /runs/{id}/model`, gRPC `SetRunModel`):
    /// `request` is `{"identify": {...}}` or `{"model": {...}}`; returns `{run, model,
    /// identification, identified_from}` (the same shape over both protocols).
    pub async fn set_run_model(&mut self, run_id: &str, request: &Value) -> anyhow::Result<Value> {
        match &mut self.inner {
            Inner::Rest { base, http } => {
                let resp = http.put(format!("{base}/runs/{run_id}/model")).json(request).send().await.context("PUT /runs/{id}/model")?;
                rest_check("PUT /runs/{id}/model", resp).await
            }
            Inner::Grpc { client } => {
                let r = client
                    .set_run_model(pb::SetRunModelRequest { run_id: run_id.into(), request_json: request.to_string() })
                    .await
                    .map_err(|s| grpc_refusal("SetRunModel", s))?
                    .into_inner();
                let parse = |t: &str| -> anyhow::Result<Value> { if t.is_empty() { Ok(Value::Null) } else { Ok(serde_json::from_str(t)?) } };
                let run = r.run.map(|s| json!({"id": s.id, "name": s.name, "status": s.status, "samples": s.samples})).unwrap_or(Value::Null);
                let from = if r.identified_from.is_empty() { Value::Null } else { Value::String(r.identified_from) };
                Ok(json!({"run": run, "model": parse(&r.model_json)?, "identification": parse(&r.identification_json)?, "identified_from": from}))
            }
        }
    }

    /// Submit a job; returns its status info.
    pub async fn execute(&mut self, process: &str, request: &Value, idempotency_key: Option<&str>) -> anyhow::Result<Value> {
        match &mut self.inner {
            Inner::Rest { base, http } => {
                let mut rb = http.post(format!("{base}/processes/{process}/execution")).json(request);
                if let Some(k) = idempotency_key {
                    rb = rb.header("Idempotency-Key", k);
                }
                let resp = rb.send().await.context("POST execution")?;
                rest_check(&format!("POST /processes/{process}/execution"), resp).await
            }
            Inner::Grpc { client } => {
                let r = client
                    .execute(pb::ExecuteRequest {
                        process_id: process.into(),
                        request_json: request.to_string(),
                        idempotency_key: idempotency_key.unwrap_or_default().into(),
                    })
                    .await
                    .map_err(|s| grpc_refusal("Execute", s))?
                    .into_inner();
                Ok(status_json(&r))
            }
        }
    }

    /// The job's status info.
    pub async fn job(&mut self, job: &str) -> anyhow::Result<Value> {
        match &mut self.inner {
            Inner::Rest { base, http } => {
                let resp = http.get(format!("{base}/jobs/{job}")).send().await.context("GET /jobs/{id}")?;
                rest_check("GET /jobs/{id}", resp).await
            }
            Inner::Grpc { client } => {
                let r = client.get_job(pb::GetJobRequest { job_id: job.into() }).await.map_err(|s| grpc_refusal("GetJob", s))?.into_inner();
                Ok(status_json(&r))
            }
        }
    }

    /// The results document of a successful job.
    pub async fn results(&mut self, job: &str) -> anyhow::Result<Value> {
        match &mut self.inner {
            Inner::Rest { base, http } => {
                let resp = http.get(format!("{base}/jobs/{job}/results")).send().await.context("GET results")?;
                rest_check("GET /jobs/{id}/results", resp).await
            }
            Inner::Grpc { client } => {
                let r = client.get_results(pb::GetResultsRequest { job_id: job.into() }).await.map_err(|s| grpc_refusal("GetResults", s))?.into_inner();
                Ok(serde_json::from_str(&r.results_json).context("GetResults: results_json is not JSON")?)
            }
        }
    }

    /// The seabed grid image of a job (REST only), `None` when the job has none.
    pub async fn grid_png(&mut self, job: &str) -> anyhow::Result<Option<Vec<u8>>> {
        match &mut self.inner {
            Inner::Rest { base, http } => {
                let resp = http.get(format!("{base}/jobs/{job}/results/grid.png")).send().await?;
                if resp.status().is_success() { Ok(Some(resp.bytes().await?.to_vec())) } else { Ok(None) }
            }
            Inner::Grpc { .. } => Ok(None),
        }
    }

    /// Follow the job's events after sequence `from` until the terminal status (the server ends
    /// the stream there), calling `on_event` for each; returns the last sequence seen. Survives
    /// outages with [`WatchPolicy::default`]: see [`Api::watch_with`].
    pub async fn watch(&mut self, job: &str, from: u64, on_event: impl FnMut(&JobEvent)) -> anyhow::Result<u64> {
        self.watch_with(job, from, &WatchPolicy::default(), on_event).await
    }

    /// [`Api::watch`] with an explicit reconnect policy. A stream that breaks, or a server that
    /// is unreachable or answers 502/503/504 (gRPC UNAVAILABLE, DEADLINE_EXCEEDED), is
    /// reconnected with exponential back-off, resuming after the last sequence seen
    /// (`Last-Event-ID` / `from_sequence`), until the job's terminal event arrives; an outage
    /// longer than `policy.outage_deadline` fails. Any other refusal (job unknown or deleted,
    /// bad token, a damaged store) fails at once.
    pub async fn watch_with(&mut self, job: &str, from: u64, policy: &WatchPolicy, mut on_event: impl FnMut(&JobEvent)) -> anyhow::Result<u64> {
        let mut last = from;
        let mut pause = policy.first_pause;
        let mut outage_since: Option<std::time::Instant> = None;
        let mut resumed_after_terminal = false;
        loop {
            let seen = last;
            match self.watch_stream(job, &mut last, &mut on_event).await {
                Ok(true) => return Ok(last),
                Ok(false) => {}
                Err(e) if is_transient(&e) => {
                    outage_since.get_or_insert_with(std::time::Instant::now);
                    tracing::warn!(error = %e, job, last, "event stream unavailable; reconnecting");
                }
                Err(e) => return Err(e),
            }
            if last > seen {
                // The stream delivered events before it broke: the server is back.
                (outage_since, pause) = (None, policy.first_pause);
            }
            // The stream ended without the terminal event: the job may have ended between
            // events (then one more resume collects the rest), or the connection broke.
            match self.job(job).await {
                Ok(st) => {
                    outage_since = None;
                    if matches!(st.get("status").and_then(|s| s.as_str()), Some("successful" | "failed" | "dismissed")) {
                        if resumed_after_terminal {
                            return Ok(last);
                        }
                        resumed_after_terminal = true;
                        continue;
                    }
                }
                Err(e) if is_transient(&e) => {
                    outage_since.get_or_insert_with(std::time::Instant::now);
                }
                Err(e) => return Err(e),
            }
            if let Some(t) = outage_since {
                if t.elapsed() > policy.outage_deadline {
                    bail!("job {job}: the server stayed unreachable for {:?} (last event {last}); resume with --from {last}", t.elapsed());
                }
            }
            tokio::time::sleep(pause).await;
            pause = (pause * 2).min(policy.max_pause);
        }
    }

    /// One connection of a watch: events after `*last` until the stream ends; `true` when it
    /// ended with the terminal event.
    async fn watch_stream(&mut self, job: &str, last: &mut u64, on_event: &mut impl FnMut(&JobEvent)) -> anyhow::Result<bool> {
        match &mut self.inner {
            Inner::Rest { base, http } => {
                let resp = http
                    .get(format!("{base}/jobs/{job}/events"))
                    .header("Accept", "text/event-stream")
                    .header("Last-Event-ID", last.to_string())
                    .send()
                    .await
                    .context("GET /jobs/{id}/events")?;
                if !resp.status().is_success() {
                    rest_check("GET /jobs/{id}/events", resp).await?;
                    bail!("event stream refused");
                }
                let mut body = resp.bytes_stream();
                let mut buf: Vec<u8> = Vec::new();
                while let Some(chunk) = body.next().await {
                    let Ok(chunk) = chunk else { break };
                    buf.extend_from_slice(&chunk);
                    while let Some(end) = buf.windows(2).position(|w| w == b"\n\n") {
                        let raw: Vec<u8> = buf.drain(..end + 2).collect();
                        let block = String::from_utf8_lossy(&raw).replace("\r\n", "\n");
                        if is_interruption(&block) {
                            // The server could not go on (its store is unreadable): resume later.
                            tracing::warn!(job, last = *last, "the server interrupted the event stream: {}", block.trim());
                            return Ok(false);
                        }
                        let Some(ev) = parse_sse_block(&block)? else {
                            continue; // keep-alive comment or retry hint
                        };
                        if deliver(ev, last, on_event) {
                            return Ok(true);
                        }
                    }
                }
                Ok(false)
            }
            Inner::Grpc { client } => {
                let mut stream = client
                    .watch_job(pb::WatchJobRequest { job_id: job.into(), from_sequence: *last })
                    .await
                    .map_err(|s| grpc_refusal("WatchJob", s))?
                    .into_inner();
                while let Some(msg) = stream.next().await {
                    let Ok(m) = msg else { break };
                    let ev = JobEvent {
                        sequence: m.sequence,
                        kind: m.r#type.clone(),
                        data: serde_json::from_str(&m.data_json).unwrap_or(Value::Null),
                        time: m.time.clone(),
                    };
                    if deliver(ev, last, on_event) {
                        return Ok(true);
                    }
                }
                Ok(false)
            }
        }
    }

    /// `GET /readyz` (REST) or a GetJob probe (gRPC): whether the server answers.
    pub async fn ready(&mut self) -> bool {
        match &mut self.inner {
            Inner::Rest { base, http } => http.get(format!("{base}/readyz")).send().await.map(|r| r.status().is_success()).unwrap_or(false),
            Inner::Grpc { client } => client.list_processes(pb::ListProcessesRequest {}).await.is_ok(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sse_blocks() {
        let ev = parse_sse_block("id: 7\nevent: progress\ndata: {\"row\":1}\n\n").unwrap().unwrap();
        assert_eq!((ev.sequence, ev.kind.as_str()), (7, "progress"));
        assert_eq!(ev.data["row"], 1);
        let ev = parse_sse_block("id:3\nevent:status\ndata:{\"sequence\":3,\"type\":\"status\",\"time\":\"t\",\"data\":{\"status\":\"successful\"}}\n").unwrap().unwrap();
        assert!(ev.is_terminal());
        assert!(parse_sse_block(": keep-alive\n\n").unwrap().is_none());
        assert!(parse_sse_block("event: x\ndata: {}\n").is_err(), "no id");
        assert!(parse_sse_block("id: 1\ndata: not json\n").is_err());
        let interrupted = "event: interrupted\nretry: 3000\ndata: {\"reason\":\"store\"}\n";
        assert!(is_interruption(interrupted));
        assert!(!is_interruption("id: 7\nevent: progress\ndata: {}\n"));
    }
}
