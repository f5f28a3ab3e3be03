//! Submitting jobs on runs and following them live with a progress bar.

use std::time::{Duration, Instant};

use anyhow::{Context, anyhow, bail};
use indicatif::{ProgressBar, ProgressStyle};
use sdpgd_server::runs::Run;
use serde_json::{Value, json};

use crate::api::Api;

/// What to build from the run (the `problem` object of an execute request on a run).
#[derive(Clone, Debug)]
pub struct JobSpec {
    /// Output rows, e.g. `["x", "y", "depth"]`.
    pub rows: Vec<String>,
    /// `"reference"` or `"control"`.
    pub input: String,
    /// Uniform problem sample rate, Hz (the thesis' mode); `None`: the samples as recorded.
    pub rate_hz: Option<f64>,
    /// Methods to compare with (e.g. `["sonar-slam"]`).
    pub compare: Vec<String>,
    /// Solver settings JSON (`estimator::SolveSettings`), if not the defaults.
    pub settings: Option<Value>,
    /// Horizon handling, if any.
    pub horizon: Option<Value>,
}

impl Default for JobSpec {
    fn default() -> Self {
        JobSpec { rows: vec!["x".into(), "y".into(), "depth".into()], input: "reference".into(), rate_hz: None, compare: vec![], settings: None, horizon: None }
    }
}

/// The execute request body for an `sdpgd` job on `run_id` (map from `map_run_id`).
pub fn execute_body(run_id: &str, map_run_id: Option<&str>, spec: &JobSpec) -> Value {
    let mut problem = json!({"rows": spec.rows, "input": spec.input});
    if let Some(r) = spec.rate_hz {
        problem["rate_hz"] = json!(r);
    }
    let mut inputs = json!({"run": run_id, "problem": problem});
    if let Some(m) = map_run_id {
        inputs["map_run"] = json!(m);
    }
    let mut body = json!({"inputs": inputs});
    if !spec.compare.is_empty() {
        body["compare"] = json!(spec.compare);
    }
    if let Some(s) = &spec.settings {
        body["settings"] = s.clone();
    }
    if let Some(h) = &spec.horizon {
        body["horizon"] = h.clone();
    }
    body
}

/// Create `run` on the server; its id.
pub async fn upload(api: &mut Api, run: &Run) -> anyhow::Result<String> {
    let s = api.create_run(run).await?;
    s.get("id").and_then(|v| v.as_str()).map(str::to_string).ok_or_else(|| anyhow!("the server's run summary has no id: {s}"))
}

/// Submit an execute request, retrying (bounded: 10 tries, 60 s) while the queue is full.
pub async fn submit(api: &mut Api, process: &str, body: &Value) -> anyhow::Result<String> {
    let start = Instant::now();
    let mut tries = 0;
    loop {
        match api.execute(process, body, None).await {
            Ok(st) => {
                return st.get("jobID").and_then(|v| v.as_str()).map(str::to_string).ok_or_else(|| anyhow!("the server's status info has no jobID: {st}"));
            }
            Err(e) => {
                let retry = e.downcast_ref::<crate::api::ApiRefusal>().and_then(|r| r.retry_after_s);
                tries += 1;
                match retry {
                    Some(s) if tries < 10 && start.elapsed() < Duration::from_secs(60) => tokio::time::sleep(Duration::from_secs_f64(s.clamp(0.1, 10.0))).await,
                    _ => return Err(e),
                }
            }
        }
    }
}

/// Follow a job's events with a progress bar (hidden when `quiet`) until it ends; returns the
/// final status info. Fails if the job did not succeed.
pub async fn follow(api: &mut Api, job: &str, quiet: bool) -> anyhow::Result<Value> {
    let bar = if quiet { ProgressBar::hidden() } else { ProgressBar::new(100) };
    bar.set_style(ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:40} {pos:>3}% {msg}").unwrap_or_else(|_| ProgressStyle::default_bar()));
    bar.enable_steady_tick(Duration::from_millis(200));
    let mut rows_done = 0usize;
    api.watch(job, 0, |ev| match ev.kind.as_str() {
        "status" => {
            if let Some(p) = ev.data.get("progress").and_then(|v| v.as_u64()) {
                bar.set_position(p.min(100));
            }
            if let Some(s) = ev.data.get("status").and_then(|v| v.as_str()) {
                bar.set_message(s.to_string());
            }
        }
        "progress" => {
            let d = &ev.data;
            bar.set_message(format!(
                "row {} {} it {} J = {}",
                d.get("row").map(|v| v.to_string()).unwrap_or_default(),
                d.get("stage").and_then(|v| v.as_str()).unwrap_or(""),
                d.get("iteration").map(|v| v.to_string()).unwrap_or_default(),
                d.get("cost").and_then(|v| v.as_f64()).map(|c| format!("{c:.4e}")).unwrap_or_default()
            ));
        }
        "row_result" => {
            rows_done += 1;
            bar.println(format!("  row result {rows_done} ready"));
        }
        "completed" => bar.set_position(100),
        _ => {}
    })
    .await
    .context("following the job's events")?;
    bar.finish_and_clear();
    let st = api.job(job).await?;
    match st.get("status").and_then(|v| v.as_str()) {
        Some("successful") => Ok(st),
        Some(s) => bail!(
            "job {job} ended {s}: {}",
            st.get("error").and_then(|e| e.get("message")).and_then(|m| m.as_str()).unwrap_or_else(|| st.get("message").and_then(|m| m.as_str()).unwrap_or(""))
        ),
        None => bail!("job {job}: no status in {st}"),
    }
}
