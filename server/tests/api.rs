//! The API as standard clients expect it, over real sockets: watch streams that end (SSE and
//! gRPC `WatchJob`), the OGC API – Processes documents and members, OpenAPI details.

mod common;

use std::time::{Duration, Instant};

use common::*;
use futures::StreamExt;
use sdpgd_proto::v1 as pb;
use serde_json::{Value, json};

fn smoother_job(seed: u64, n_t: usize) -> Value {
    json!({"inputs": {"problem": synthetic_problem(seed, n_t)}})
}

/// A job that runs for seconds (full-horizon SDP over 40 steps, then GD).
fn long_job() -> Value {
    json!({"inputs": {"problem": random_problem(9, 40, 3, 2)}, "settings": {"warm_start": {"kind": "sdp_full_horizon"}, "sdp": {"form": "split"}}})
}

/// How long a watch that should end at once may take.
const AT_ONCE: Duration = Duration::from_secs(5);

/// GET the events with `Last-Event-ID` and/or `?after=`; (status, headers, body text), the body
/// read to its end within `AT_ONCE`.
async fn events_raw(http: &str, id: &str, last_event_id: Option<&str>, after: Option<&str>) -> (u16, reqwest::header::HeaderMap, String) {
    let c = reqwest::Client::new();
    let mut url = format!("{http}/jobs/{id}/events");
    if let Some(a) = after {
        url.push_str(&format!("?after={a}"));
    }
    let mut r = c.get(url);
    if let Some(l) = last_event_id {
        r = r.header("Last-Event-ID", l);
    }
    let resp = tokio::time::timeout(AT_ONCE, r.send()).await.expect("events: no answer").expect("events");
    let status = resp.status().as_u16();
    let headers = resp.headers().clone();
    let text = tokio::time::timeout(AT_ONCE, resp.text()).await.expect("the event stream did not end").expect("body");
    (status, headers, text)
}

async fn grpc_events(grpc: &str, id: &str, from: u64) -> Result<(tonic::metadata::MetadataMap, Vec<pb::JobEvent>), tonic::Status> {
    let mut c = pb::sdpgd_client::SdpgdClient::connect(grpc.to_string()).await.unwrap();
    let resp = c.watch_job(pb::WatchJobRequest { job_id: id.into(), from_sequence: from }).await?;
    let md = resp.metadata().clone();
    let mut s = resp.into_inner();
    let mut out = Vec::new();
    while let Some(e) = tokio::time::timeout(Duration::from_secs(120), s.next()).await.expect("gRPC watch did not end") {
        out.push(e?);
    }
    Ok((md, out))
}

fn assert_field(status: u16, body: &str, field: &str) {
    assert_eq!(status, 400, "{body}");
    let v: Value = serde_json::from_str(body).unwrap_or(Value::Null);
    assert_eq!(v["field"], field, "the problem names the field: {body}");
}

fn assert_grpc_field(e: &tonic::Status, field: &str) {
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    assert_eq!(e.metadata().get("x-field").and_then(|v| v.to_str().ok()), Some(field), "{e:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_watch_resumed_at_or_after_the_last_event_ends_at_once() {
    let s = TestServer::start(|_| {}).await;
    let (st, _, v) = submit(&s.http, "smoother", &smoother_job(5, 10), None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let all = read_sse(&format!("{}/jobs/{id}/events", s.http), None, Duration::from_secs(30)).await;
    let n = all.last().expect("events").id;
    assert_eq!(all.last().unwrap().data["status"], "successful");

    // REST: resuming at the terminal event is 204 (an EventSource stops reconnecting), at once,
    // by header or by query.
    for (hdr, q) in [(Some(n.to_string()), None), (None, Some(n.to_string()))] {
        let (st, h, body) = events_raw(&s.http, &id, hdr.as_deref(), q.as_deref()).await;
        assert_eq!(st, 204, "resume at {n} ({hdr:?}, {q:?}): {body}");
        assert_eq!(h["x-job-status"], "successful");
        assert!(body.is_empty());
    }
    // One before the end: just the terminal event, then the stream ends.
    let (st, _, body) = events_raw(&s.http, &id, Some(&(n - 1).to_string()), None).await;
    assert_eq!(st, 200);
    let evs: Vec<Sse> = body.split("\n\n").filter_map(parse_sse_block).collect();
    assert_eq!(evs, all[all.len() - 1..].to_vec());

    // Out of range: past the last event, over 2⁶³ − 1, over u64, not a number — 400 naming the field.
    let past = (n + 1).to_string();
    for bad in [past.as_str(), "9223372036854775808", "18446744073709551616", "-1", "abc"] {
        let (st, _, body) = events_raw(&s.http, &id, Some(bad), None).await;
        assert_field(st, &body, "Last-Event-ID");
        let (st, _, body) = events_raw(&s.http, &id, None, Some(bad)).await;
        assert_field(st, &body, "after");
    }

    // gRPC: the same stream, the same ends.
    let (md, evs) = grpc_events(&s.grpc, &id, n).await.expect("watch at the end");
    assert!(evs.is_empty(), "{evs:?}");
    assert_eq!(md.get("x-job-status").and_then(|v| v.to_str().ok()), Some("successful"));
    let (_, evs) = grpc_events(&s.grpc, &id, n - 1).await.expect("watch before the end");
    assert_eq!(evs.iter().map(|e| e.sequence).collect::<Vec<_>>(), [n]);
    assert_eq!(evs[0].r#type, "status");
    for bad in [n + 1, 1 << 63, u64::MAX] {
        let e = grpc_events(&s.grpc, &id, bad).await.expect_err("out of range");
        assert_grpc_field(&e, "from_sequence");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn deleting_a_running_job_ends_its_watchers_with_a_terminal_event() {
    let s = TestServer::start(|c| c.workers = 1).await;
    let (st, _, v) = submit(&s.http, "sdpgd", &long_job(), None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    wait_running(&s.http, &id, Duration::from_secs(30)).await;
    let sse = tokio::spawn({
        let url = format!("{}/jobs/{id}/events", s.http);
        async move { read_sse(&url, None, Duration::from_secs(30)).await }
    });
    let grpc = tokio::spawn({
        let (g, id) = (s.grpc.clone(), id.clone());
        async move { grpc_events(&g, &id, 0).await }
    });
    tokio::time::sleep(Duration::from_millis(500)).await;
    let r = reqwest::Client::new().delete(format!("{}/jobs/{id}", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let asked = Instant::now();
    let sse = sse.await.unwrap();
    let (_, grpc) = grpc.await.unwrap().expect("gRPC watch");
    eprintln!("watchers ended {:?} after the delete", asked.elapsed());
    let last = sse.last().expect("SSE events");
    assert_eq!((last.event.as_str(), last.data["status"].as_str()), ("status", Some("dismissed")), "{last:?}");
    let ids: Vec<u64> = sse.iter().map(|e| e.id).collect();
    assert_eq!(ids, (1..=ids.len() as u64).collect::<Vec<_>>(), "no gaps, the terminal event continues the sequence");
    let g = grpc.last().expect("gRPC events");
    assert_eq!(g.r#type, "status");
    let data: Value = serde_json::from_str(&g.data_json).unwrap();
    assert_eq!(data["status"], "dismissed", "{data}");
    assert_eq!(g.sequence, grpc.len() as u64);
    // The job is gone: a new watch is 404.
    let (st, _, _) = events_raw(&s.http, &id, None, None).await;
    assert_eq!(st, 404);
    s.stop().await;
}

const EXC: &str = "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/";

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn landing_page_conformance_and_process_descriptions() {
    let s = TestServer::start(|c| c.auth_token = Some("tok".into())).await;
    let c = reqwest::Client::new();
    // `/` is JSON for API clients, the browser page for browsers; both open.
    let r = c.get(format!("{}/", s.http)).header("Accept", "application/json").send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("application/json"));
    let landing: Value = r.json().await.unwrap();
    let link = |rel: &str| landing["links"].as_array().unwrap().iter().find(|l| l["rel"] == rel).map(|l| l["href"].as_str().unwrap().to_string());
    assert_eq!(link("service-desc"), Some(format!("{}/openapi.json", s.http)), "absolute links, as OWSLib follows them");
    let forwarded: Value = reqwest::Client::new()
        .get(format!("{}/", s.http))
        .header("x-forwarded-host", "maps.example.org")
        .header("x-forwarded-proto", "https")
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert!(forwarded["links"].as_array().unwrap().iter().all(|l| l["href"].as_str().unwrap().starts_with("https://maps.example.org/")), "{forwarded}");
    let odd: Value = reqwest::Client::new().get(format!("{}/", s.http)).header("x-forwarded-host", "evil\"host").send().await.unwrap().json().await.unwrap();
    assert!(odd["links"][0]["href"].as_str().unwrap().starts_with('/'), "an impossible host is not echoed: {odd}");
    let three = landing["links"].as_array().unwrap().iter().find(|l| l["type"] == "application/vnd.oai.openapi+json;version=3.0").expect("a 3.0 service-desc");
    let (st, doc) = get_json(three["href"].as_str().unwrap()).await;
    assert_eq!((st, doc["openapi"].as_str()), (200, Some("3.0.3")));
    assert_eq!(link("http://www.opengis.net/def/rel/ogc/1.0/conformance"), Some(format!("{}/conformance", s.http)));
    assert_eq!(link("http://www.opengis.net/def/rel/ogc/1.0/processes"), Some(format!("{}/processes", s.http)));
    assert_eq!(link("http://www.opengis.net/def/rel/ogc/1.0/job-list"), Some(format!("{}/jobs", s.http)));
    let r = c.get(format!("{}/", s.http)).send().await.unwrap();
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("application/json"), "no Accept: JSON");
    let r = c.get(format!("{}/", s.http)).header("Accept", "text/html,application/xhtml+xml,*/*;q=0.8").send().await.unwrap();
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("text/html"), "a browser gets the page");
    let conf: Value = c.get(format!("{}/conformance", s.http)).send().await.unwrap().json().await.unwrap();
    let classes: Vec<&str> = conf["conformsTo"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    for cl in ["core", "ogc-process-description", "json", "job-list", "dismiss"] {
        assert!(classes.contains(&format!("http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/{cl}").as_str()), "{classes:?}");
    }
    // Descriptions: inputs and outputs with JSON Schemas; unknown process = no-such-process.
    for p in ["sdpgd", "smoother", "smoothing-spline", "sonar-slam", "sonar-slam-prefiltered"] {
        let d: Value = c.get(format!("{}/processes/{p}", s.http)).bearer_auth("tok").send().await.unwrap().json().await.unwrap();
        assert_eq!(d["id"], p);
        for io in ["inputs", "outputs"] {
            let m = d[io].as_object().unwrap_or_else(|| panic!("{p}: no {io}: {d}"));
            assert!(!m.is_empty());
            for (k, v) in m {
                assert!(v["schema"].is_object(), "{p} {io}.{k} has no schema");
            }
        }
        assert_eq!(d["inputs"]["run"]["schema"]["type"], "string");
    }
    let r = c.get(format!("{}/processes/nope", s.http)).bearer_auth("tok").send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert_eq!(r.json::<Value>().await.unwrap()["type"], format!("{EXC}no-such-process"));
    let r = c.get(format!("{}/jobs/0190f0f0-0000-7000-8000-000000000000", s.http)).bearer_auth("tok").send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert_eq!(r.json::<Value>().await.unwrap()["type"], format!("{EXC}no-such-job"));
    // The bearer scheme is case-insensitive (RFC 7235), REST and gRPC.
    let r = c.get(format!("{}/jobs", s.http)).header("Authorization", "bearer tok").send().await.unwrap();
    assert_eq!(r.status(), 200);
    let mut g = s.grpc_client().await;
    let mut req = tonic::Request::new(pb::ListProcessesRequest {});
    req.metadata_mut().insert("authorization", "BEARER tok".parse().unwrap());
    g.list_processes(req).await.expect("case-insensitive scheme over gRPC");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn execute_members_shape_the_results_and_outputs_are_addressable() {
    let s = TestServer::start(|_| {}).await;
    let c = reqwest::Client::new();
    let problem = synthetic_problem(6, 10);
    let post = |body: Value, prefer: Option<&'static str>| {
        let mut r = c.post(format!("{}/processes/smoother/execution", s.http)).json(&body);
        if let Some(p) = prefer {
            r = r.header("Prefer", p);
        }
        r.send()
    };
    // Native (no OGC members), the document form, the raw form.
    let r = post(json!({"inputs": {"problem": problem}}), None).await.unwrap();
    assert_eq!(r.status(), 201);
    assert!(r.headers().get("preference-applied").is_none());
    let native = r.json::<Value>().await.unwrap()["jobID"].as_str().unwrap().to_string();
    let r = post(json!({"inputs": {"problem": problem}, "response": "document"}), Some("respond-async")).await.unwrap();
    assert_eq!(r.status(), 201);
    assert_eq!(r.headers()["preference-applied"], "respond-async");
    let document = r.json::<Value>().await.unwrap()["jobID"].as_str().unwrap().to_string();
    let r = post(json!({"inputs": {"problem": problem}, "response": "raw", "outputs": {"predicted": {"format": {"mediaType": "application/json"}}}}), Some("wait=10, respond-async")).await.unwrap();
    assert_eq!(r.status(), 201);
    assert_eq!(r.headers()["preference-applied"], "respond-async");
    let raw = r.json::<Value>().await.unwrap()["jobID"].as_str().unwrap().to_string();
    // Bad members name the field.
    for (body, field) in [
        (json!({"inputs": {"problem": problem}, "response": "inline"}), "response"),
        (json!({"inputs": {"problem": problem}, "response": "raw"}), "response"),
        (json!({"inputs": {"problem": problem}, "outputs": {"grid": {}}}), "outputs.grid"),
        (json!({"inputs": {"problem": problem}, "outputs": ["theta"]}), "outputs"),
    ] {
        let r = post(body, None).await.unwrap();
        assert_eq!(r.status(), 400);
        assert_eq!(r.json::<Value>().await.unwrap()["field"], field);
    }
    for id in [&native, &document, &raw] {
        assert_eq!(wait_terminal(&s.http, id, Duration::from_secs(60)).await["status"], "successful");
    }
    let (_, full) = get_json(&format!("{}/jobs/{native}/results", s.http)).await;
    assert!(full.get("timings").is_some() && full.get("theta").is_some(), "native: the whole document: {full}");
    let (_, doc) = get_json(&format!("{}/jobs/{document}/results", s.http)).await;
    let keys: Vec<&str> = doc.as_object().unwrap().keys().map(String::as_str).collect();
    assert!(keys.contains(&"theta") && keys.contains(&"predicted") && !keys.contains(&"timings"), "document: outputs only: {keys:?}");
    assert_eq!(doc["theta"], full["theta"], "the same estimate");
    let (_, r) = get_json(&format!("{}/jobs/{raw}/results", s.http)).await;
    assert_eq!(r, full["predicted"], "raw: the one output's value");
    // One output by id; unknown or not made = 404.
    let (st, theta) = get_json(&format!("{}/jobs/{native}/results/theta", s.http)).await;
    assert_eq!(st, 200);
    assert_eq!(theta, full["theta"]);
    assert_eq!(get_json(&format!("{}/jobs/{native}/results/nope", s.http)).await.0, 404);
    assert_eq!(get_json(&format!("{}/jobs/{native}/results/grid", s.http)).await.0, 404);
    // Dismiss answers `dismissed` (also for a finished job) and the job is gone.
    let r = c.delete(format!("{}/jobs/{raw}", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.json::<Value>().await.unwrap()["status"], "dismissed");
    let r = c.get(format!("{}/jobs/{raw}/results", s.http)).send().await.unwrap();
    assert_eq!(r.json::<Value>().await.unwrap()["type"], format!("{EXC}no-such-job"));
    let mut g = s.grpc_client().await;
    let d = g.delete_job(pb::DeleteJobRequest { job_id: document.clone() }).await.unwrap().into_inner();
    assert_eq!(d.job.unwrap().status, pb::JobState::Dismissed as i32);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn results_not_ready_and_unknown_runs() {
    let s = TestServer::start(|c| c.workers = 1).await;
    let (_, _, v) = submit(&s.http, "sdpgd", &long_job(), None).await;
    let id = v["jobID"].as_str().unwrap().to_string();
    let (st, p) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    assert_eq!(st, 404);
    assert_eq!(p["type"], format!("{EXC}result-not-ready"));
    let (st, p) = get_json(&format!("{}/jobs/{id}/results/theta", s.http)).await;
    assert_eq!((st, p["type"].as_str()), (404, Some(format!("{EXC}result-not-ready").as_str())));
    reqwest::Client::new().delete(format!("{}/jobs/{id}", s.http)).send().await.unwrap();
    // An unknown run named in a request: REST 400 naming the field, gRPC NOT_FOUND with x-field.
    let body = json!({"inputs": {"run": "0190f0f0-0000-7000-8000-00000000abcd"}});
    let (st, _, p) = submit(&s.http, "smoother", &body, None).await;
    assert_eq!((st, p["field"].as_str()), (400, Some("inputs.run")), "{p}");
    let mut g = s.grpc_client().await;
    let e = g
        .execute(pb::ExecuteRequest { process_id: "smoother".into(), request_json: body.to_string(), idempotency_key: String::new() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound, "{e:?}");
    assert_eq!(e.metadata().get("x-field").unwrap(), "inputs.run");
    // gRPC names the list fields as the proto does.
    let e = g.list_jobs(pb::ListJobsRequest { created_after: "yesterday".into(), ..Default::default() }).await.unwrap_err();
    assert_eq!(e.metadata().get("x-field").unwrap(), "created_after");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn job_list_takes_type_datetime_and_repeated_status() {
    let s = TestServer::start(|c| c.workers = 1).await;
    let t_before = chrono::Utc::now();
    let mut ids = Vec::new();
    for i in 0..4 {
        let (_, _, v) = submit(&s.http, "smoother", &smoother_job(i, 8), None).await;
        ids.push(v["jobID"].as_str().unwrap().to_string());
    }
    for id in &ids {
        wait_terminal(&s.http, id, Duration::from_secs(60)).await;
    }
    // A dismissed job: queued behind a long one, then cancelled.
    let (_, _, v) = submit(&s.http, "sdpgd", &long_job(), None).await;
    let long = v["jobID"].as_str().unwrap().to_string();
    let (_, _, v) = submit(&s.http, "smoother", &smoother_job(9, 8), None).await;
    let queued = v["jobID"].as_str().unwrap().to_string();
    let c = reqwest::Client::new();
    c.post(format!("{}/jobs/{queued}/cancel", s.http)).send().await.unwrap();
    assert_eq!(wait_terminal(&s.http, &queued, Duration::from_secs(10)).await["status"], "dismissed");
    let list = |q: &str| {
        let url = format!("{}/jobs?{q}", s.http);
        async move {
            let (st, v) = get_json(&url).await;
            assert_eq!(st, 200, "{url}: {v}");
            v
        }
    };
    let ids_of = |v: &Value| v["jobs"].as_array().unwrap().iter().map(|j| j["jobID"].as_str().unwrap().to_string()).collect::<Vec<_>>();
    // Repeated status, paged two at a time: every successful or dismissed job once, newest first.
    let mut seen = Vec::new();
    let mut page = list("status=successful&status=dismissed&limit=2").await;
    loop {
        seen.extend(ids_of(&page));
        let Some(next) = page["links"].as_array().unwrap().iter().find(|l| l["rel"] == "next") else { break };
        let (_, p) = get_json(&format!("{}{}", s.http, next["href"].as_str().unwrap())).await;
        page = p;
    }
    let mut want: Vec<String> = ids.iter().cloned().chain([queued.clone()]).collect();
    want.reverse();
    assert_eq!(seen, want, "repeated status over pages");
    assert!(!seen.contains(&long));
    // type: every job is a `process` job.
    assert_eq!(ids_of(&list("type=process&status=successful").await).len(), 4);
    assert!(ids_of(&list("type=coverage").await).is_empty());
    // datetime: an open interval from before the first job has them all; one ending before has none.
    let start = t_before.to_rfc3339_opts(chrono::SecondsFormat::Millis, true);
    assert_eq!(ids_of(&list(&format!("datetime={start}/..&status=successful")).await).len(), 4);
    assert!(ids_of(&list(&format!("datetime=../{}", (t_before - chrono::Duration::seconds(5)).to_rfc3339_opts(chrono::SecondsFormat::Millis, true))).await).is_empty());
    for (q, field) in [("datetime=soon", "datetime"), ("status=sleeping", "status"), ("limit=1001", "limit"), ("limit=x", "limit"), ("colour=red", "colour"), ("run=a&run=b", "run")] {
        let (st, v) = get_json(&format!("{}/jobs?{q}", s.http)).await;
        assert_eq!((st, v["field"].as_str()), (400, Some(field)), "{q}: {v}");
    }
    c.delete(format!("{}/jobs/{long}", s.http)).send().await.unwrap();
    s.stop().await;
}

#[test]
fn openapi_document_declares_parameters_security_and_problem_responses() {
    let doc = sdpgd_server::rest::openapi_value();
    assert_eq!(doc["components"]["securitySchemes"]["bearer"]["scheme"], "bearer");
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            let what = format!("{method} {path}");
            for p in op["parameters"].as_array().into_iter().flatten() {
                let name = p["name"].as_str().unwrap();
                if p["in"] == "path" {
                    assert!(path.contains(&format!("{{{name}}}")), "{what}: path parameter `{name}` is not in the path");
                }
                if name == "limit" {
                    assert_eq!((p["schema"]["minimum"].as_u64(), p["schema"]["maximum"].as_u64()), (Some(1), Some(1000)), "{what}");
                }
            }
            let open = sdpgd_server::openapi::OPEN_PATHS.contains(&path.as_str());
            let responses = op["responses"].as_object().unwrap();
            assert_eq!(responses.contains_key("401"), !open, "{what}: 401 iff protected");
            assert_eq!(op["security"].as_array().unwrap().is_empty(), open, "{what}: security");
            for (code, r) in responses {
                if code.as_str() >= "400" {
                    let content = r["content"].as_object().unwrap_or_else(|| panic!("{what} {code}: no content"));
                    assert!(content.contains_key("application/problem+json") && !content.contains_key("application/json"), "{what} {code}");
                }
            }
        }
    }
    let q = |path: &str, name: &str| {
        doc["paths"][path]["get"]["parameters"].as_array().unwrap().iter().find(|p| p["name"] == name).cloned().unwrap_or_else(|| panic!("{path} lacks {name}"))
    };
    for name in ["status", "type", "processID", "run", "datetime", "createdAfter", "createdBefore", "limit", "cursor"] {
        assert_eq!(q("/jobs", name)["in"], "query", "/jobs {name}");
    }
    assert_eq!(q("/runs", "cursor")["in"], "query");
    assert_eq!(doc["paths"]["/runs"]["post"]["parameters"][0]["in"], "query");
    for p in ["/", "/conformance", "/jobs/{jobId}/results/{outputId}"] {
        assert!(doc["paths"].get(p).is_some(), "OpenAPI lacks {p}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn reflection_answers_v1_and_v1alpha() {
    let s = TestServer::start(|c| c.auth_token = Some("tok".into())).await;
    let ch = tonic::transport::Channel::from_shared(s.grpc.clone()).unwrap().connect().await.unwrap();
    {
        use tonic_reflection::pb::v1alpha::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1alpha::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1alpha::server_reflection_response::MessageResponse;
        use tonic_reflection::pb::v1alpha::ServerReflectionRequest;
        let mut c = ServerReflectionClient::new(ch.clone());
        let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
        let mut resp = c.server_reflection_info(futures::stream::iter(vec![req])).await.expect("v1alpha is served").into_inner();
        let r = resp.next().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(l)) = r.message_response else { panic!("{r:?}") };
        let names: Vec<String> = l.service.into_iter().map(|s| s.name).collect();
        assert!(names.contains(&"sdpgd.v1.Sdpgd".to_string()), "{names:?}");
    }
    {
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
        use tonic_reflection::pb::v1::ServerReflectionRequest;
        let mut c = ServerReflectionClient::new(ch);
        let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::FileContainingSymbol("sdpgd.v1.Sdpgd".into())) };
        let mut resp = c.server_reflection_info(futures::stream::iter(vec![req])).await.expect("v1 is served").into_inner();
        let r = resp.next().await.unwrap().unwrap();
        assert!(matches!(r.message_response, Some(MessageResponse::FileDescriptorResponse(_))), "{r:?}");
    }
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_grpc_message_over_the_transport_limit_is_resource_exhausted_naming_the_field() {
    // Body limit 64 KiB: the handlers refuse a JSON field over it (RESOURCE_EXHAUSTED naming the
    // field); the transport refuses a message over 2 × limit + 1 MiB before any handler runs.
    let s = TestServer::start(|c| c.max_body_bytes = 64 << 10).await;
    let mut g = s.grpc_client().await;
    let over = |n: usize| pb::ExecuteRequest { process_id: "sdpgd".into(), request_json: format!("{{\"pad\": \"{}\"}}", "x".repeat(n)), idempotency_key: String::new() };
    let e = g.execute(over(100 << 10)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert_eq!(e.metadata().get("x-field").unwrap(), "request_json");
    let e = g.execute(over(2 << 20)).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
    assert_eq!(e.metadata().get("x-field").unwrap(), "message");
    // The connection still serves.
    g.list_processes(pb::ListProcessesRequest {}).await.expect("still serving");
    s.stop().await;
}

/// The token is checked on the routes that exist: a method a route does not have is 405 with its
/// `Allow` (with or without a token, as the OpenAPI document says), an unknown path 404, and a
/// declared operation without the token 401.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_undeclared_method_is_405_with_or_without_the_token() {
    let s = TestServer::start(|c| c.auth_token = Some("tok".into())).await;
    let c = reqwest::Client::new();
    for token in [None, Some("tok"), Some("wrong")] {
        let with = |r: reqwest::RequestBuilder| match token {
            Some(t) => r.bearer_auth(t),
            None => r,
        };
        for (method, path) in [(reqwest::Method::PUT, "/jobs"), (reqwest::Method::PATCH, "/processes/sdpgd"), (reqwest::Method::GET, "/runs/import")] {
            let r = with(c.request(method.clone(), format!("{}{path}", s.http))).send().await.unwrap();
            assert_eq!(r.status(), 405, "{method} {path} with {token:?}");
            assert!(r.headers().contains_key("allow"), "{method} {path}: Allow header");
        }
        let r = with(c.get(format!("{}/no/such/route", s.http))).send().await.unwrap();
        assert_eq!(r.status(), 404, "unknown path with {token:?}");
    }
    let r = c.get(format!("{}/jobs", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 401, "a declared operation still needs the token");
    assert_eq!(r.headers()["www-authenticate"], "Bearer");
    let r = c.get(format!("{}/jobs", s.http)).bearer_auth("tok").send().await.unwrap();
    assert_eq!(r.status(), 200);
    s.stop().await;
}

/// Every operation the OpenAPI document marks as secured answers 401 without the token (and the
/// open ones do not): a route added without the token check, or documented as open while it is
/// checked, fails here.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn every_secured_operation_needs_the_token_and_the_open_ones_do_not() {
    let s = TestServer::start(|c| c.auth_token = Some("tok".into())).await;
    let c = reqwest::Client::new();
    let doc: Value = c.get(format!("{}/openapi.json", s.http)).send().await.unwrap().json().await.unwrap();
    let mut secured = 0;
    for (path, ops) in doc["paths"].as_object().unwrap() {
        let concrete: String = path.split('/').map(|seg| if seg.starts_with('{') { "x" } else { seg }).collect::<Vec<_>>().join("/");
        for (method, op) in ops.as_object().unwrap() {
            let Ok(m) = reqwest::Method::from_bytes(method.to_uppercase().as_bytes()) else { continue };
            let needs_token = op["security"].as_array().is_some_and(|a| !a.is_empty());
            let st = c.request(m.clone(), format!("{}{concrete}", s.http)).send().await.unwrap().status();
            if needs_token {
                secured += 1;
                assert_eq!(st, 401, "{method} {path} is documented as secured");
            } else {
                assert_ne!(st, 401, "{method} {path} is documented as open");
            }
        }
    }
    assert!(secured >= 15, "only {secured} secured operations found");
    s.stop().await;
}
