//! Tracing: the request id of a submission (REST `x-request-id`, gRPC `x-request-id` metadata)
//! is a field of the job's log span, so every log line of the job's worker names it. The server
//! runs as a separate process with `RUST_LOG=info`; its stderr is read after it stops.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::Duration;

use common::*;
use sdpgd_proto::v1 as pb;
use serde_json::{Value, json};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_request_id_is_carried_into_the_job_logs() {
    let dir = tempfile::tempdir().unwrap();
    let log_path = dir.path().join("server.log");
    let log = std::fs::File::create(&log_path).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_sdpgd-server"))
        .arg("serve")
        .env("SDPGD_DATA_DIR", dir.path().join("data"))
        .env("SDPGD_HTTP_ADDR", "127.0.0.1:0")
        .env("SDPGD_GRPC_ADDR", "127.0.0.1:0")
        .env("SDPGD_WORKERS", "1")
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::from(log))
        .spawn()
        .expect("start sdpgd-server");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).expect("address line");
    let addrs: Value = serde_json::from_str(&line).unwrap();
    let http = format!("http://{}", addrs["http"].as_str().unwrap());
    let grpc = format!("http://{}", addrs["grpc"].as_str().unwrap());

    // REST, with the caller's request id.
    let body = json!({"inputs": {"problem": synthetic_problem(1, 10)}, "settings": quick_settings()});
    let r = reqwest::Client::new()
        .post(format!("{http}/processes/sdpgd/execution"))
        .header("x-request-id", "rest-req-7f3a")
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    assert_eq!(r.headers()["x-request-id"], "rest-req-7f3a", "the id is echoed");
    let rest_job = r.json::<Value>().await.unwrap()["jobID"].as_str().unwrap().to_string();
    wait_terminal(&http, &rest_job, Duration::from_secs(60)).await;

    // gRPC, with the id in the metadata.
    let mut c = pb::sdpgd_client::SdpgdClient::connect(grpc).await.unwrap();
    let mut req = tonic::Request::new(pb::ExecuteRequest {
        process_id: "smoother".into(),
        request_json: json!({"inputs": {"problem": synthetic_problem(2, 10)}}).to_string(),
        ..Default::default()
    });
    req.metadata_mut().insert("x-request-id", "grpc-req-91c2".parse().unwrap());
    let grpc_job = c.execute(req).await.unwrap().into_inner().job_id;
    wait_terminal(&http, &grpc_job, Duration::from_secs(60)).await;

    sigterm(child.id());
    let _ = child.wait();
    let logs = std::fs::read_to_string(&log_path).unwrap();
    for (rid, job) in [("rest-req-7f3a", &rest_job), ("grpc-req-91c2", &grpc_job)] {
        for what in ["job started", "job finished"] {
            assert!(
                logs.lines().any(|l| l.contains(what) && l.contains(rid) && l.contains(job.as_str())),
                "no `{what}` line with request id {rid} and job {job} in:\n{logs}"
            );
        }
    }
}

/// Ask the server to stop gracefully (SIGTERM), like an orchestrator would.
fn sigterm(pid: u32) {
    let _ = Command::new("kill").arg("-TERM").arg(pid.to_string()).status();
}
