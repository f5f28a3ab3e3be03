//! The service over real sockets (REST and gRPC on port 0, embedded SQLite in a temp dir).

mod common;

use std::collections::HashSet;
use std::time::{Duration, Instant};

use common::*;
use futures::StreamExt;
use sdpgd_proto::v1 as pb;
use serde_json::{Value, json};

fn smoother_job(seed: u64, n_t: usize) -> Value {
    json!({"inputs": {"problem": synthetic_problem(seed, n_t)}})
}

fn sdpgd_job(seed: u64, n_t: usize) -> Value {
    json!({"inputs": {"problem": synthetic_problem(seed, n_t)}, "settings": quick_settings()})
}

async fn grpc_results(c: &mut pb::sdpgd_client::SdpgdClient<tonic::transport::Channel>, id: &str) -> Value {
    let t0 = Instant::now();
    loop {
        let j = c.get_job(pb::GetJobRequest { job_id: id.into() }).await.unwrap().into_inner();
        let st = pb::JobState::try_from(j.status).unwrap();
        if matches!(st, pb::JobState::Successful | pb::JobState::Failed | pb::JobState::Dismissed) {
            assert_eq!(st, pb::JobState::Successful, "gRPC job failed: {:?}", j.error);
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(120));
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let r = c.get_results(pb::GetResultsRequest { job_id: id.into() }).await.unwrap().into_inner();
    serde_json::from_str(&r.results_json).unwrap()
}

async fn same_over_rest_and_grpc(process: &str, body: Value) {
    let s = TestServer::start(|_| {}).await;
    let (st, h, v) = submit(&s.http, process, &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    assert_eq!(h["location"], format!("/jobs/{id}").as_str());
    let done = wait_terminal(&s.http, &id, Duration::from_secs(120)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (_, rest) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;

    let mut c = s.grpc_client().await;
    let j = c
        .execute(pb::ExecuteRequest { process_id: process.into(), request_json: body.to_string(), idempotency_key: String::new() })
        .await
        .unwrap()
        .into_inner();
    assert_ne!(j.job_id, id);
    let grpc = grpc_results(&mut c, &j.job_id).await;
    assert!(rest.get("theta").is_some(), "results carry θ: {rest}");
    assert_eq!(without_timings(&rest), without_timings(&grpc), "REST and gRPC results differ");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn rest_and_grpc_give_the_same_result_smoother() {
    same_over_rest_and_grpc("smoother", smoother_job(3, 20)).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn rest_and_grpc_give_the_same_result_sdpgd() {
    same_over_rest_and_grpc("sdpgd", sdpgd_job(4, 12)).await;
}

fn check_sequence(events: &[(u64, String, Value)], what: &str) {
    assert!(!events.is_empty(), "{what}: no events");
    for (i, e) in events.iter().enumerate() {
        assert_eq!(e.0, i as u64 + 1, "{what}: sequence numbers must be 1, 2, … without gaps: {:?}", events.iter().map(|e| e.0).collect::<Vec<_>>());
    }
    let last = events.last().unwrap();
    assert_eq!(last.1, "status", "{what}: the last event is the terminal status");
    assert_eq!(last.2["status"], "successful", "{what}");
    assert_eq!(events[0].1, "status");
    assert_eq!(events[0].2["status"], "accepted", "{what}: the first event is the accepted status");
}

async fn grpc_watch(grpc: String, id: String, from: u64) -> Vec<(u64, String, Value)> {
    let mut c = pb::sdpgd_client::SdpgdClient::connect(grpc).await.unwrap();
    let mut s = c.watch_job(pb::WatchJobRequest { job_id: id, from_sequence: from }).await.unwrap().into_inner();
    let mut out = Vec::new();
    while let Some(e) = tokio::time::timeout(Duration::from_secs(120), s.next()).await.expect("watch timed out") {
        let e = e.unwrap();
        out.push((e.sequence, e.r#type, serde_json::from_str(&e.data_json).unwrap()));
    }
    out
}

async fn sse_watch(url: String, from: Option<u64>) -> Vec<(u64, String, Value)> {
    read_sse(&url, from, Duration::from_secs(120)).await.into_iter().map(|e| (e.id, e.event, e.data)).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn watchers_get_every_event_in_order_and_late_watchers_the_history() {
    let s = TestServer::start(|c| c.workers = 1).await;
    // Hold the only worker with a first job, so the watched job is queued when watchers attach.
    let (_, _, first) = submit(&s.http, "sdpgd", &sdpgd_job(1, 30), None).await;
    let (st, _, v) = submit(&s.http, "sdpgd", &sdpgd_job(2, 16), None).await;
    assert_eq!(st, 201);
    let id = v["jobID"].as_str().unwrap().to_string();
    let url = format!("{}/jobs/{id}/events", s.http);
    let mut tasks = Vec::new();
    for _ in 0..3 {
        tasks.push(tokio::spawn(sse_watch(url.clone(), None)));
        tasks.push(tokio::spawn(grpc_watch(s.grpc.clone(), id.clone(), 0)));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.push(t.await.unwrap());
    }
    for (i, evs) in all.iter().enumerate() {
        check_sequence(evs, &format!("watcher {i}"));
        assert_eq!(evs, &all[0], "watcher {i} saw different events");
    }
    let kinds: HashSet<&str> = all[0].iter().map(|e| e.1.as_str()).collect();
    for k in ["status", "progress", "row_result", "completed"] {
        assert!(kinds.contains(k), "no `{k}` event: {kinds:?}");
    }
    // Row results: one per output row (n_y = 2), each with its θ.
    let rows: Vec<&Value> = all[0].iter().filter(|e| e.1 == "row_result").map(|e| &e.2).collect();
    assert_eq!(rows.len(), 2);
    // A late watcher gets the whole history, then the stream ends.
    let late = sse_watch(url.clone(), None).await;
    assert_eq!(late, all[0]);
    let late_grpc = grpc_watch(s.grpc.clone(), id.clone(), 0).await;
    assert_eq!(late_grpc, all[0]);
    // Resuming after event k gives k+1 … exactly.
    let k = 3u64;
    let resumed = sse_watch(url.clone(), Some(k)).await;
    assert_eq!(resumed, all[0][k as usize..].to_vec());
    let resumed = grpc_watch(s.grpc.clone(), id.clone(), k).await;
    assert_eq!(resumed, all[0][k as usize..].to_vec());
    let _ = first;
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_full_queue_refuses_with_429_and_resource_exhausted_and_loses_nothing() {
    let s = TestServer::start(|c| {
        c.workers = 1;
        c.max_queued = 2;
        c.retry_after_s = 7;
    })
    .await;
    let body = smoother_job(5, 40);
    let mut rest = Vec::new();
    for i in 0..12 {
        let http = s.http.clone();
        let body = body.clone();
        rest.push(tokio::spawn(async move { submit(&http, "smoother", &body, Some(&format!("flood-{i}"))).await }));
    }
    let mut grpc = Vec::new();
    for i in 0..12 {
        let url = s.grpc.clone();
        let body = body.clone();
        grpc.push(tokio::spawn(async move {
            let mut c = pb::sdpgd_client::SdpgdClient::connect(url).await.unwrap();
            c.execute(pb::ExecuteRequest { process_id: "smoother".into(), request_json: body.to_string(), idempotency_key: format!("gflood-{i}") }).await
        }));
    }
    let mut accepted = Vec::new();
    let mut refused = 0;
    for t in rest {
        let (st, h, v) = t.await.unwrap();
        match st {
            201 => accepted.push(v["jobID"].as_str().unwrap().to_string()),
            429 => {
                refused += 1;
                assert_eq!(h["retry-after"], "7");
                assert_eq!(v["code"], "queue_full");
                assert_eq!(v["status"], 429);
            }
            other => panic!("unexpected status {other}: {v}"),
        }
    }
    for t in grpc {
        match t.await.unwrap() {
            Ok(r) => accepted.push(r.into_inner().job_id),
            Err(e) => {
                assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
                assert_eq!(e.metadata().get("retry-after").unwrap(), "7");
                refused += 1;
            }
        }
    }
    assert!(refused > 0, "a flood of 24 into a queue of 2 must be refused in part");
    assert!(!accepted.is_empty());
    for id in &accepted {
        let done = wait_terminal(&s.http, id, Duration::from_secs(120)).await;
        assert_eq!(done["status"], "successful", "{done}");
        let (st, r) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
        assert_eq!(st, 200, "{r}");
    }
    // The store holds exactly the accepted jobs.
    let (_, list) = get_json(&format!("{}/jobs?limit=1000", s.http)).await;
    let listed: HashSet<String> = list["jobs"].as_array().unwrap().iter().map(|j| j["jobID"].as_str().unwrap().to_string()).collect();
    assert_eq!(listed, accepted.iter().cloned().collect::<HashSet<_>>());
    s.stop().await;
}

/// Bound on the time from the cancel request to the job's `dismissed` state. Cancellation is
/// checked by Clarabel's termination callback once per interior-point iteration and by GD once
/// per iteration; what cannot be interrupted is Clarabel's set-up and one iteration.
const CANCEL_BOUND: Duration = Duration::from_secs(3);

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn cancel_while_running_stops_the_solver_within_the_bound() {
    let s = TestServer::start(|c| c.workers = 1).await;
    // A big problem: full-horizon SDP over 40 steps (seconds of Clarabel), then GD.
    let body = json!({"inputs": {"problem": random_problem(9, 40, 3, 2)}, "settings": {"warm_start": {"kind": "sdp_full_horizon"}, "sdp": {"form": "split"}}});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    wait_running(&s.http, &id, Duration::from_secs(30)).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let c = reqwest::Client::new();
    let asked = Instant::now();
    let r = c.post(format!("{}/jobs/{id}/cancel", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let done = wait_terminal(&s.http, &id, Duration::from_secs(60)).await;
    let took = asked.elapsed();
    assert_eq!(done["status"], "dismissed", "{done}");
    assert_eq!(done["error"]["code"], "cancelled");
    assert!(took < CANCEL_BOUND, "cancel took {took:?}, over the bound {CANCEL_BOUND:?}");
    eprintln!("cancel → dismissed in {took:?}");
    // Cancelling a finished job returns its state, not an error.
    let r = c.post(format!("{}/jobs/{id}/cancel", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["status"], "dismissed");
    // No results for a dismissed job.
    let (st, v) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    assert_eq!(st, 404, "{v}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn idempotency_keys_return_the_same_job_or_conflict() {
    let s = TestServer::start(|_| {}).await;
    let a = smoother_job(1, 10);
    let b = smoother_job(2, 10);
    let (s1, _, v1) = submit(&s.http, "smoother", &a, Some("key-1")).await;
    let (s2, h2, v2) = submit(&s.http, "smoother", &a, Some("key-1")).await;
    assert_eq!((s1, s2), (201, 200));
    assert_eq!(v1["jobID"], v2["jobID"]);
    assert_eq!(h2["location"], format!("/jobs/{}", v1["jobID"].as_str().unwrap()).as_str());
    let (s3, _, v3) = submit(&s.http, "smoother", &b, Some("key-1")).await;
    assert_eq!(s3, 409, "{v3}");
    assert_eq!(v3["code"], "idempotency_conflict");
    let mut c = s.grpc_client().await;
    let same = c
        .execute(pb::ExecuteRequest { process_id: "smoother".into(), request_json: a.to_string(), idempotency_key: "key-1".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(same.job_id, v1["jobID"].as_str().unwrap());
    let e = c
        .execute(pb::ExecuteRequest { process_id: "smoother".into(), request_json: b.to_string(), idempotency_key: "key-1".into() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::Aborted);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_inputs_get_precise_4xx_and_invalid_argument() {
    let s = TestServer::start(|c| c.max_body_bytes = 200_000).await;
    let c = reqwest::Client::new();
    let good = synthetic_problem(1, 5);
    let mut nan_like = good.clone();
    nan_like["measurements"][2][1] = json!("NaN");
    let mut short = good.clone();
    short["measurements"].as_array_mut().unwrap().pop();
    let cases: Vec<(&str, String, u16, &str)> = vec![
        ("bad JSON", "{\"inputs\": ".into(), 400, "body"),
        ("not an object", "[1, 2]".into(), 400, ""),
        ("unknown top-level field", json!({"inputs": {"problem": good}, "colour": 1}).to_string(), 400, "colour"),
        ("missing inputs", json!({"settings": {}}).to_string(), 400, "inputs"),
        ("unknown setting", json!({"inputs": {"problem": good}, "settings": {"gd": {"max_iterations": 3}}}).to_string(), 400, "settings.gd"),
        ("wrong setting type", json!({"inputs": {"problem": good}, "settings": {"gd": {"max_iter": "many"}}}).to_string(), 400, "settings.gd.max_iter"),
        ("misspelt warm-start member", json!({"inputs": {"problem": good}, "settings": {"warm_start": {"kind": "sdp_batched", "batch_sise": 3}}}).to_string(), 400, "settings.warm_start.batch_sise"),
        ("member of another warm start", json!({"inputs": {"problem": good}, "settings": {"warm_start": {"kind": "smoother", "batch_size": 3}}}).to_string(), 400, "settings.warm_start.batch_size"),
        ("unknown noise-scale member", json!({"inputs": {"problem": good}, "settings": {"noise_scale": {"kind": "evidence", "factor": 2}}}).to_string(), 400, "settings.noise_scale.factor"),
        ("invalid setting value", json!({"inputs": {"problem": good}, "settings": {"warm_start": {"kind": "sdp_batched", "batch_size": 0}}}).to_string(), 400, "settings.warm_start.batch_size"),
        ("number out of range", "{\"inputs\": {\"problem\": {}}, \"settings\": {\"time_limit_s\": 1e999}}".into(), 400, "body"),
        ("string for a number in the problem", json!({"inputs": {"problem": nan_like}}).to_string(), 400, "inputs.problem"),
        ("wrong shape in the problem", json!({"inputs": {"problem": short}}).to_string(), 400, "inputs.problem"),
        ("unknown compare method", json!({"inputs": {"problem": good}, "compare": ["magic"]}).to_string(), 400, "compare[0]"),
        ("bad horizon", json!({"inputs": {"problem": good}, "horizon": {"mode": "truncate", "max_steps": 0}}).to_string(), 400, "horizon.max_steps"),
        ("unknown horizon mode", json!({"inputs": {"problem": good}, "horizon": {"mode": "sideways"}}).to_string(), 400, "horizon"),
        ("unknown run", json!({"inputs": {"run": "no-such-run"}}).to_string(), 400, "inputs.run"),
        ("sonar-slam without runs", json!({"inputs": {"problem": good}}).to_string(), 422, "inputs.run"),
    ];
    for (what, body, status, field) in &cases {
        let process = if what.starts_with("sonar") { "sonar-slam" } else { "sdpgd" };
        let r = c.post(format!("{}/processes/{process}/execution", s.http)).body(body.clone()).send().await.unwrap();
        assert_eq!(r.status().as_u16(), *status, "{what}");
        assert_eq!(r.headers()["content-type"], "application/problem+json", "{what}");
        let v: Value = r.json().await.unwrap();
        assert_eq!(v["status"], *status, "{what}: {v}");
        let got = v["field"].as_str().unwrap_or("");
        assert!(got.starts_with(field), "{what}: field `{got}` should start with `{field}` ({v})");
        assert!(!v["detail"].as_str().unwrap().is_empty(), "{what}");
        // The same request over gRPC.
        if body.starts_with('{') || body.starts_with('[') {
            let mut g = s.grpc_client().await;
            let e = g
                .execute(pb::ExecuteRequest { process_id: process.into(), request_json: body.clone(), idempotency_key: String::new() })
                .await
                .unwrap_err();
            // An unknown id named in the request: REST 400 (the request is bad), gRPC NOT_FOUND (the proto's code for unknown ids).
            let want = match (*status, *what) {
                (422, _) => tonic::Code::FailedPrecondition,
                (_, "unknown run") => tonic::Code::NotFound,
                _ => tonic::Code::InvalidArgument,
            };
            assert_eq!(e.code(), want, "{what}: {e:?}");
            if !field.is_empty() {
                let f = e.metadata().get("x-field").map(|v| v.to_str().unwrap().to_string()).unwrap_or_default();
                let want_field = if *field == "body" { "request_json" } else { field };
                assert!(f.starts_with(want_field), "{what}: gRPC x-field `{f}`");
            }
        }
    }
    // Unknown ids and processes.
    let r = c.get(format!("{}/jobs/0190f0f0-0000-7000-8000-000000000000", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 404);
    let r = c.post(format!("{}/processes/nope/execution", s.http)).body("{}").send().await.unwrap();
    assert_eq!(r.status(), 404);
    let r = c.get(format!("{}/jobs?status=sleeping", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 400);
    assert_eq!(r.json::<Value>().await.unwrap()["field"], "status");
    let r = c.get(format!("{}/jobs?limit=0", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 400);
    let r = c.get(format!("{}/jobs?color=red", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 400);
    let mut g = s.grpc_client().await;
    let e = g.get_job(pb::GetJobRequest { job_id: "missing".into() }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    // Oversized body → 413.
    let big = format!("{{\"inputs\": {{\"problem\": {{\"pad\": \"{}\"}}}}}}", "x".repeat(300_000));
    let r = c.post(format!("{}/processes/sdpgd/execution", s.http)).body(big.clone()).send().await.unwrap();
    assert_eq!(r.status(), 413);
    assert_eq!(r.json::<Value>().await.unwrap()["field"], "body");
    let e = g.execute(pb::ExecuteRequest { process_id: "sdpgd".into(), request_json: big, idempotency_key: String::new() }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn runs_whole_and_in_batches_with_size_limit() {
    let s = TestServer::start(|c| c.max_run_samples = 200).await;
    let c = reqwest::Client::new();
    let stream = |t0: f64, n: usize| json!({"columns": ["depth"], "t": (0..n).map(|k| t0 + k as f64).collect::<Vec<_>>(), "values": (0..n).map(|k| [k as f64]).collect::<Vec<_>>()});
    // Whole.
    let r = c.post(format!("{}/runs", s.http)).json(&json!({"name": "whole", "depth": stream(0.0, 10)})).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["status"], "closed");
    assert_eq!(v["samples"], 10);
    let whole = v["id"].as_str().unwrap().to_string();
    // Open + batches + close.
    let r = c.post(format!("{}/runs?open=true", s.http)).json(&json!({"name": "live"})).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let id = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    for b in 0..3 {
        let r = c.post(format!("{}/runs/{id}/batches", s.http)).json(&json!({"depth": stream(10.0 * b as f64, 10)})).send().await.unwrap();
        assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    }
    // A batch that goes back in time is refused with the field.
    let r = c.post(format!("{}/runs/{id}/batches", s.http)).json(&json!({"depth": stream(0.0, 2)})).send().await.unwrap();
    assert_eq!(r.status(), 400);
    assert_eq!(r.json::<Value>().await.unwrap()["field"], "depth.t[0]");
    // Over the size limit → 413, nothing appended.
    let r = c.post(format!("{}/runs/{id}/batches", s.http)).json(&json!({"depth": stream(100.0, 500)})).send().await.unwrap();
    assert_eq!(r.status(), 413);
    let r = c.post(format!("{}/runs/{id}/close", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    assert_eq!((v["status"].as_str(), v["samples"].as_u64(), v["batches"].as_u64()), (Some("closed"), Some(30), Some(3)));
    let r = c.post(format!("{}/runs/{id}/batches", s.http)).json(&json!({"depth": stream(200.0, 2)})).send().await.unwrap();
    assert_eq!(r.status(), 409);
    let (st, data) = get_json(&format!("{}/runs/{id}/data", s.http)).await;
    assert_eq!(st, 200);
    assert_eq!(data["depth"]["t"].as_array().unwrap().len(), 30);
    // A whole run over the limit.
    let r = c.post(format!("{}/runs", s.http)).json(&json!({"name": "big", "depth": stream(0.0, 300)})).send().await.unwrap();
    assert_eq!(r.status(), 413);
    // gRPC: upload in a stream, get, list, delete.
    let mut g = s.grpc_client().await;
    let msgs = vec![
        pb::UploadRunRequest { item: Some(pb::upload_run_request::Item::Start(pb::UploadStart { run_json: json!({"name": "g"}).to_string(), run_id: String::new() })) },
        pb::UploadRunRequest { item: Some(pb::upload_run_request::Item::BatchJson(json!({"depth": stream(0.0, 5)}).to_string())) },
        pb::UploadRunRequest { item: Some(pb::upload_run_request::Item::BatchJson(json!({"depth": stream(5.0, 5)}).to_string())) },
    ];
    let up = g.upload_run(futures::stream::iter(msgs)).await.unwrap().into_inner();
    assert_eq!((up.status.as_str(), up.samples, up.batches), ("closed", 10, 2));
    let got = g.get_run(pb::GetRunRequest { id: up.id.clone() }).await.unwrap().into_inner();
    let run: Value = serde_json::from_str(&got.run_json).unwrap();
    assert_eq!(run["depth"]["t"].as_array().unwrap().len(), 10);
    let list = g.list_runs(pb::ListRunsRequest { limit: 2, cursor: String::new() }).await.unwrap().into_inner();
    assert_eq!(list.runs.len(), 2);
    assert!(!list.next_cursor.is_empty());
    let rest = g.list_runs(pb::ListRunsRequest { limit: 2, cursor: list.next_cursor }).await.unwrap().into_inner();
    assert_eq!(rest.runs.len(), 1);
    assert!(rest.next_cursor.is_empty());
    g.delete_run(pb::DeleteRunRequest { id: whole.clone() }).await.unwrap();
    let r = c.get(format!("{}/runs/{whole}", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 404);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn job_listing_filters_and_paginates_and_delete_dismisses() {
    let s = TestServer::start(|c| c.workers = 1).await;
    let mut ids = Vec::new();
    for i in 0..5 {
        let (_, _, v) = submit(&s.http, "smoother", &smoother_job(i, 8), None).await;
        ids.push(v["jobID"].as_str().unwrap().to_string());
    }
    for id in &ids {
        wait_terminal(&s.http, id, Duration::from_secs(60)).await;
    }
    let (_, p1) = get_json(&format!("{}/jobs?limit=2&processID=smoother&status=successful", s.http)).await;
    assert_eq!(p1["jobs"].as_array().unwrap().len(), 2);
    let next = p1["links"].as_array().unwrap().iter().find(|l| l["rel"] == "next").expect("next link")["href"].as_str().unwrap().to_string();
    let (_, p2) = get_json(&format!("{}{next}", s.http)).await;
    let (_, p3) = get_json(&format!("{}{}", s.http, p2["links"].as_array().unwrap().iter().find(|l| l["rel"] == "next").unwrap()["href"].as_str().unwrap())).await;
    assert_eq!(p3["jobs"].as_array().unwrap().len(), 1);
    assert!(p3["links"].as_array().unwrap().iter().all(|l| l["rel"] != "next"));
    let mut seen: Vec<String> = [&p1, &p2, &p3].iter().flat_map(|p| p["jobs"].as_array().unwrap().iter().map(|j| j["jobID"].as_str().unwrap().to_string())).collect();
    seen.reverse();
    assert_eq!(seen, ids, "pages are newest first and cover every job once");
    let (_, none) = get_json(&format!("{}/jobs?processID=sdpgd", s.http)).await;
    assert_eq!(none["jobs"].as_array().unwrap().len(), 0);
    let c = reqwest::Client::new();
    let r = c.delete(format!("{}/jobs/{}", s.http, ids[0])).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let r = c.get(format!("{}/jobs/{}", s.http, ids[0])).send().await.unwrap();
    assert_eq!(r.status(), 404);
    let r = c.get(format!("{}/jobs/{}/results", s.http, ids[0])).send().await.unwrap();
    assert_eq!(r.status(), 404);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn health_metrics_auth_and_reflection() {
    let s = TestServer::start(|c| c.auth_token = Some("s3cret".into())).await;
    let c = reqwest::Client::new();
    assert_eq!(c.get(format!("{}/healthz", s.http)).send().await.unwrap().status(), 200);
    assert_eq!(c.get(format!("{}/readyz", s.http)).send().await.unwrap().status(), 200);
    let r = c.get(format!("{}/jobs", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 401);
    let r = c.get(format!("{}/jobs", s.http)).bearer_auth("wrong").send().await.unwrap();
    assert_eq!(r.status(), 401);
    let r = c.post(format!("{}/processes/smoother/execution", s.http)).bearer_auth("s3cret").json(&smoother_job(1, 6)).send().await.unwrap();
    assert_eq!(r.status(), 201);
    assert!(r.headers().contains_key("x-request-id"));
    let id = r.json::<Value>().await.unwrap()["jobID"].as_str().unwrap().to_string();
    let t0 = Instant::now();
    loop {
        let v: Value = c.get(format!("{}/jobs/{id}", s.http)).bearer_auth("s3cret").send().await.unwrap().json().await.unwrap();
        if v["status"] == "successful" {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "{v}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let m = c.get(format!("{}/metrics", s.http)).send().await.unwrap().text().await.unwrap();
    for name in ["sdpgd_queue_depth", "sdpgd_jobs{", "sdpgd_http_requests_total", "sdpgd_http_request_duration_seconds", "sdpgd_solve_duration_seconds"] {
        assert!(m.contains(name), "metrics lack {name}:\n{m}");
    }
    // gRPC: the token is required on sdpgd rpcs, health stays open.
    let mut g = s.grpc_client().await;
    let e = g.list_processes(pb::ListProcessesRequest {}).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::Unauthenticated);
    let mut req = tonic::Request::new(pb::ListProcessesRequest {});
    req.metadata_mut().insert("authorization", "Bearer s3cret".parse().unwrap());
    let l = g.list_processes(req).await.unwrap().into_inner();
    assert_eq!(l.processes.iter().map(|p| p.id.as_str()).collect::<Vec<_>>(), ["sdpgd", "smoother", "smoothing-spline", "sonar-slam", "sonar-slam-prefiltered", "survey-grid"]);
    let ch = tonic::transport::Channel::from_shared(s.grpc.clone()).unwrap().connect().await.unwrap();
    let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
    let st = h.check(tonic_health::pb::HealthCheckRequest { service: "sdpgd.v1.Sdpgd".into() }).await.unwrap().into_inner();
    assert_eq!(st.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    s.stop().await;
}

#[test]
fn openapi_document_is_current() {
    let generated = serde_json::to_string_pretty(&sdpgd_server::rest::openapi_value()).unwrap() + "\n";
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/openapi.json");
    if std::env::var_os("UPDATE_OPENAPI").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(committed == generated, "server/docs/openapi.json is stale: run `UPDATE_OPENAPI=1 cargo test -p sdpgd-server --test service openapi`");
    let v: Value = serde_json::from_str(&generated).unwrap();
    for p in ["/processes", "/processes/{processId}/execution", "/jobs", "/jobs/{jobId}", "/jobs/{jobId}/events", "/jobs/{jobId}/results", "/runs", "/runs/{runId}/batches", "/runs/import", "/healthz"] {
        assert!(v["paths"].get(p).is_some(), "OpenAPI lacks {p}");
    }
}

#[test]
fn proto_services_match_the_core_operations() {
    let proto = sdpgd_proto::PROTO_SOURCE;
    let rpcs: Vec<&str> = proto
        .lines()
        .filter_map(|l| l.trim().strip_prefix("rpc "))
        .map(|l| l.split('(').next().unwrap().trim())
        .collect();
    let ops: Vec<&str> = sdpgd_server::ops::CORE_OPERATIONS.iter().map(|(_, rpc)| *rpc).collect();
    assert_eq!(rpcs, ops, "proto rpcs and core operations differ");
    // Every rpc and message field is commented.
    let lines: Vec<&str> = proto.lines().collect();
    for (i, l) in lines.iter().enumerate() {
        let t = l.trim();
        let is_field = t.ends_with(';') && t.contains(" = ") && !t.starts_with("//") && !t.starts_with("option") && !t.starts_with("syntax") && !t.starts_with("package");
        if t.starts_with("rpc ") || t.starts_with("message ") || is_field {
            assert!(lines[i - 1].trim().starts_with("//"), "line {} lacks a comment: {t}", i + 1);
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn horizon_truncate_and_windows() {
    let s = TestServer::start(|_| {}).await;
    let problem = synthetic_problem(8, 12);
    let (_, _, v) = submit(&s.http, "sdpgd", &json!({"inputs": {"problem": problem}, "settings": quick_settings(), "horizon": {"mode": "truncate", "max_steps": 7}}), None).await;
    let id = v["jobID"].as_str().unwrap().to_string();
    assert_eq!(wait_terminal(&s.http, &id, Duration::from_secs(120)).await["status"], "successful");
    let (_, r) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    assert_eq!(r["theta"].as_array().unwrap().len(), 7);
    let (_, _, v) = submit(&s.http, "sdpgd", &json!({"inputs": {"problem": problem}, "settings": quick_settings(), "horizon": {"mode": "windows", "window": 5}}), None).await;
    let id = v["jobID"].as_str().unwrap().to_string();
    assert_eq!(wait_terminal(&s.http, &id, Duration::from_secs(120)).await["status"], "successful");
    let (_, r) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    let w = r["windows"].as_array().unwrap();
    assert_eq!(w.iter().map(|x| x["theta"].as_array().unwrap().len()).collect::<Vec<_>>(), [5, 5, 2]);
    assert_eq!(w.iter().map(|x| x["start_step"].as_u64().unwrap()).collect::<Vec<_>>(), [0, 5, 10]);
    // Compare: the smoother's θ alongside.
    let (_, _, v) = submit(&s.http, "sdpgd", &json!({"inputs": {"problem": problem}, "settings": quick_settings(), "compare": ["smoother"]}), None).await;
    let id = v["jobID"].as_str().unwrap().to_string();
    assert_eq!(wait_terminal(&s.http, &id, Duration::from_secs(120)).await["status"], "successful");
    let (_, r) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    assert_eq!(r["compare"]["smoother"]["theta"].as_array().unwrap().len(), 12);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn import_refuses_bad_options_and_unusable_recordings_precisely() {
    let s = TestServer::start(|_| {}).await;
    let c = reqwest::Client::new();
    let r = c.post(format!("{}/runs/import?format=tarball", s.http)).body(vec![1u8, 2, 3]).send().await.unwrap();
    assert_eq!(r.status(), 400);
    assert_eq!(r.json::<Value>().await.unwrap()["field"], "format");
    let r = c.post(format!("{}/runs/import?name=x", s.http)).body(b"not a bag at all".to_vec()).send().await.unwrap();
    assert_eq!(r.status(), 422);
    let v: Value = r.json().await.unwrap();
    assert!(v["detail"].as_str().unwrap().contains("import."), "{v}");
    let r = c.post(format!("{}/runs/import", s.http)).body(Vec::<u8>::new()).send().await.unwrap();
    assert_eq!(r.status(), 400);
    let mut g = s.grpc_client().await;
    let msgs = vec![
        pb::ImportRunChunk { item: Some(pb::import_run_chunk::Item::Options(pb::ImportOptions { name: "g".into(), format: String::new(), topics: Default::default(), profile: String::new() })) },
        pb::ImportRunChunk { item: Some(pb::import_run_chunk::Item::Data(b"#ROSBAG V2.0\ntruncated".to_vec())) },
    ];
    let e = g.import_run(futures::stream::iter(msgs)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::FailedPrecondition, "{e:?}");
    s.stop().await;
}

/// A ROS 2 sqlite3 bag (written by rosbags, `server/tests/fixtures/`) of another vehicle, with its
/// vehicle profile as a document: REST (`?profile=` TOML) and gRPC (`ImportOptions.profile`)
/// import it to the same run; a bad profile is 400 / INVALID_ARGUMENT naming the field.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_ros2_sqlite3_bag_imports_with_a_profile_over_rest_and_grpc() {
    let s = TestServer::start(|_| {}).await;
    let c = reqwest::Client::new();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let bytes = std::fs::read(root.join("tests/fixtures/standard_dvl_db3/standard_dvl_db3.db3")).unwrap();
    let profile = std::fs::read_to_string(root.join("../docs/profiles/standard-body-dvl.toml")).unwrap();
    let r = c.post(format!("{}/runs/import", s.http)).query(&[("profile", profile.as_str()), ("name", "db3 over rest")]).body(bytes.clone()).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let id = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    let (st, rest_run) = get_json(&format!("{}/runs/{id}/data", s.http)).await;
    assert_eq!(st, 200, "{rest_run}");
    let v = &rest_run["dvl_velocity"]["values"][0];
    assert_eq!((v[0].as_f64(), v[1].as_f64(), v[2].as_f64()), (Some(0.9), Some(-0.05), Some(0.1)), "{v}");
    assert_eq!(rest_run["beam_directions"], json!([[0.0, 0.0, 1.0]]));

    let mut g = s.grpc_client().await;
    let options = pb::ImportOptions { name: "db3 over grpc".into(), format: "sqlite3".into(), topics: Default::default(), profile: profile.clone() };
    let msgs = vec![
        pb::ImportRunChunk { item: Some(pb::import_run_chunk::Item::Options(options)) },
        pb::ImportRunChunk { item: Some(pb::import_run_chunk::Item::Data(bytes[..bytes.len() / 2].to_vec())) },
        pb::ImportRunChunk { item: Some(pb::import_run_chunk::Item::Data(bytes[bytes.len() / 2..].to_vec())) },
    ];
    let summary = g.import_run(futures::stream::iter(msgs)).await.unwrap().into_inner();
    let (_, grpc_run) = get_json(&format!("{}/runs/{}/data", s.http, summary.id)).await;
    for k in ["dvl_velocity", "ranges", "attitude", "inputs", "beam_directions"] {
        assert_eq!(grpc_run[k], rest_run[k], "{k}");
    }

    let bad = profile.replace("rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]", "rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]");
    let r = c.post(format!("{}/runs/import", s.http)).query(&[("profile", bad.as_str())]).body(bytes.clone()).send().await.unwrap();
    assert_eq!(r.status(), 400);
    assert_eq!(r.json::<Value>().await.unwrap()["field"], "profile.dvl.rotation");
    let options = pb::ImportOptions { name: "bad".into(), format: String::new(), topics: Default::default(), profile: bad };
    let msgs = vec![pb::ImportRunChunk { item: Some(pb::import_run_chunk::Item::Options(options)) }, pb::ImportRunChunk { item: Some(pb::import_run_chunk::Item::Data(bytes)) }];
    let e = g.import_run(futures::stream::iter(msgs)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert!(e.message().contains("profile.dvl.rotation") || e.metadata().get("x-field").is_some_and(|f| f == "profile.dvl.rotation"), "{e:?}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_job_over_a_run_reaches_the_problem_builder() {
    let s = TestServer::start(|_| {}).await;
    let c = reqwest::Client::new();
    let depth = json!({"columns": ["depth"], "t": [0.0, 1.0, 2.0], "values": [[1.0], [1.1], [1.2]]});
    let r = c.post(format!("{}/runs", s.http)).json(&json!({"name": "only depth", "depth": depth})).send().await.unwrap();
    let run = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    // A bad builder option is refused at submission with its path.
    let (st, _, v) = submit(&s.http, "sdpgd", &json!({"inputs": {"run": run, "problem": {"rate_hz": -1.0}}}), None).await;
    assert_eq!((st, v["field"].as_str()), (400, Some("inputs.problem.rate_hz")), "{v}");
    let (st, _, v) = submit(&s.http, "sdpgd", &json!({"inputs": {"run": run, "problem": {"rows": ["z"]}}}), None).await;
    assert_eq!(st, 400, "{v}");
    assert!(v["field"].as_str().unwrap().starts_with("inputs.problem.rows"), "{v}");
    // A run without navigation streams: the job runs the builder and fails with its reason.
    let (st, _, v) = submit(&s.http, "sdpgd", &json!({"inputs": {"run": run, "problem": {"rows": ["depth"]}}}), None).await;
    assert_eq!(st, 201, "{v}");
    assert_eq!(v["runs"], json!([run]));
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "failed", "{done}");
    assert_eq!(done["error"]["code"], "invalid_run", "{done}");
    let (_, l) = get_json(&format!("{}/jobs?run={run}", s.http)).await;
    assert_eq!(l["jobs"].as_array().unwrap().len(), 1);
    s.stop().await;
}
