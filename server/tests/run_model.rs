//! A vehicle model stored with a run (`PUT/GET/DELETE /runs/{id}/model`, gRPC SetRunModel /
//! GetRunModel / DeleteRunModel): identified from a turning "chirp" run in the body frame,
//! used by a job on another run, given as is; bad requests name the field.

mod common;

use std::time::Duration;

use common::straight::{DEPTH, seabed};
use common::{TestServer, get_json, submit, wait_terminal};
use sdpgd_proto::v1 as pb;
use sdpgd_server::runs::{GroundTruth, InputKind, Run, Stream};
use serde_json::{Value, json};

const DT: f64 = 0.5;

/// A run of a vehicle whose velocity dynamics are linear in its own frame,
/// ν_{k+1} = A_v ν_k + B_v u_k with u = [surge, heave, yaw_rate] commands, turning:
/// ψ_{k+1} = ψ_k + dt·u_k[2], p_{k+1} = p_k + dt R_z(ψ_k) ν_k. The DVL reports ν (the body frame;
/// level attitude), the attitude the heading.
fn turning_run(name: &str, n: usize, phase: f64) -> Run {
    let av = [[0.85, 0.0, 0.0], [0.0, 0.7, 0.0], [0.0, 0.0, 0.75]];
    let bv = [[0.15, 0.0, 0.0], [0.0, 0.0, 0.06], [0.0, 0.25, 0.0]];
    let t: Vec<f64> = (0..n).map(|k| k as f64 * DT).collect();
    let (mut p, mut nu, mut psi) = ([0.0f64, 0.0, DEPTH], [1.0f64, 0.0, 0.0], 0.0f64);
    let (mut u_rows, mut dvl, mut att, mut pos, mut ranges) = (vec![], vec![], vec![], vec![], vec![]);
    for k in 0..n {
        let s = k as f64 + phase;
        let u = [1.0 + 0.5 * (0.07 * s).sin() + 0.3 * ((k / 9) % 3) as f64, 0.2 * (0.11 * s).cos(), 0.3 * (0.05 * s + 0.002 * s * s).sin()];
        u_rows.push(u.to_vec());
        dvl.push(nu.to_vec());
        att.push(vec![0.0, 0.0, psi]);
        pos.push(p.to_vec());
        ranges.push(vec![seabed(p[0]) - p[2]]);
        let (sn, cs) = psi.sin_cos();
        let v = [cs * nu[0] - sn * nu[1], sn * nu[0] + cs * nu[1], nu[2]];
        for j in 0..3 {
            p[j] += DT * v[j];
        }
        let mut next = [0.0; 3];
        for i in 0..3 {
            next[i] = (0..3).map(|j| av[i][j] * nu[j] + bv[i][j] * u[j]).sum();
        }
        nu = next;
        psi += DT * u[2];
    }
    Run {
        name: name.into(),
        input_kind: Some(InputKind::VelocityCommand),
        inputs: Some(Stream::new(&["surge", "heave", "yaw_rate"], t.clone(), u_rows)),
        dvl_velocity: Some(Stream::new(&["u", "v", "w"], t.clone(), dvl)),
        attitude: Some(Stream::new(&["roll", "pitch", "yaw"], t.clone(), att)),
        ranges: Some(Stream::new(&["beam0"], t.clone(), ranges)),
        ground_truth: Some(GroundTruth { position: Some(Stream::new(&["x", "y", "z"], t.clone(), pos)), ..GroundTruth::default() }),
        ..Run::default()
    }
}

async fn create(http: &str, run: &Run) -> String {
    let r = reqwest::Client::new().post(format!("{http}/runs")).json(run).send().await.unwrap();
    assert_eq!(r.status(), 201);
    r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string()
}

async fn put_model(http: &str, id: &str, body: &Value) -> (u16, Value) {
    let r = reqwest::Client::new().put(format!("{http}/runs/{id}/model")).json(body).send().await.unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_model_identified_from_a_chirp_run_is_stored_and_used() {
    let s = TestServer::start(|_| {}).await;
    let chirp = create(&s.http, &turning_run("chirp", 400, 0.0)).await;
    let survey = create(&s.http, &turning_run("survey", 200, 37.0)).await;

    // Nothing stored yet.
    let (code, v) = get_json(&format!("{}/runs/{survey}/model", s.http)).await;
    assert_eq!(code, 404, "{v}");

    // Identify from the chirp run, store with the survey run.
    let (code, v) = put_model(&s.http, &survey, &json!({"identify": {"from_run": chirp, "structure": "grey_box", "rate_hz": 2.0}})).await;
    assert_eq!(code, 200, "{v}");
    assert_eq!(v["identified_from"], chirp.as_str());
    let rep = &v["identification"];
    assert_eq!(rep["velocity_frame"], "body");
    assert_eq!(rep["parameters"], 18);
    assert_eq!(rep["stable"], true);
    for f in rep["validation"]["fit_percent"].as_array().unwrap() {
        assert!(f.as_f64().unwrap() > 99.0, "validation fit {}", rep["validation"]);
    }
    let model = v["model"].clone();
    assert_eq!(model["velocity_frame"], "body");
    assert_eq!(model["inputs"], json!(["surge", "heave", "yaw_rate"]));
    assert!(model["source"].as_str().unwrap().contains("identified from run \"chirp\""), "{}", model["source"]);
    // The velocity block is the generating one (body frame).
    let a = |i: usize, j: usize| model["A"][i][j].as_f64().unwrap();
    assert!((a(3, 3) - 0.85).abs() < 1e-3 && (a(4, 4) - 0.7).abs() < 1e-3 && (a(5, 5) - 0.75).abs() < 1e-3, "{}", model["A"]);
    assert!(v["run"]["streams"].as_array().unwrap().iter().any(|x| x == "model"));

    // Stored: GET returns it, and the run's data carry it.
    let (code, g) = get_json(&format!("{}/runs/{survey}/model", s.http)).await;
    assert_eq!(code, 200);
    assert_eq!(g["model"], model);
    assert_eq!(g["identification"], Value::Null);
    let (_, data) = get_json(&format!("{}/runs/{survey}/data", s.http)).await;
    assert_eq!(data["model"], model);

    // A job on the survey run uses the stored model ("model": "auto" takes the run's).
    let (code, _, j) = submit(&s.http, "sdpgd", &json!({"inputs": {"run": survey, "problem": {"rows": ["x", "y", "depth"]}}}), None).await;
    assert_eq!(code, 201, "{j}");
    let id = j["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(120)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (_, r) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    assert_eq!(r["built"]["model"], model, "the job used the stored model");
    assert_eq!(r["built"]["identification"], Value::Null, "nothing identified in the job");

    // The same over gRPC: set (black box this time), get, delete.
    let mut c = s.grpc_client().await;
    let req = json!({"identify": {"from_run": chirp, "structure": "black_box"}}).to_string();
    let m = c.set_run_model(pb::SetRunModelRequest { run_id: survey.clone(), request_json: req }).await.unwrap().into_inner();
    assert_eq!(m.identified_from, chirp);
    let rep: Value = serde_json::from_str(&m.identification_json).unwrap();
    assert_eq!(rep["parameters"], 72);
    assert_eq!(rep["stable"], true);
    let got = c.get_run_model(pb::GetRunRequest { id: survey.clone() }).await.unwrap().into_inner();
    assert_eq!(got.model_json, m.model_json);
    assert!(got.identification_json.is_empty());
    let (_, rest) = get_json(&format!("{}/runs/{survey}/model", s.http)).await;
    assert_eq!(rest["model"], serde_json::from_str::<Value>(&got.model_json).unwrap(), "REST and gRPC show the same model");
    c.delete_run_model(pb::GetRunRequest { id: survey.clone() }).await.unwrap();
    let e = c.get_run_model(pb::GetRunRequest { id: survey.clone() }).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);

    // Given as is (REST), then removed (REST).
    let given = json!({"states": ["x", "y", "z", "vx", "vy", "vz"], "inputs": ["surge", "heave", "yaw_rate"], "dt": 0.5,
        "A": [[1,0,0,0.5,0,0],[0,1,0,0,0.5,0],[0,0,1,0,0,0.5],[0,0,0,0.8,0,0],[0,0,0,0,0.8,0],[0,0,0,0,0,0.8]],
        "B": [[0,0,0],[0,0,0],[0,0,0],[0.2,0,0],[0,0,0],[0,0.2,0]]});
    let (code, v) = put_model(&s.http, &survey, &json!({"model": given})).await;
    assert_eq!(code, 200, "{v}");
    assert_eq!(v["model"]["source"], "given");
    assert_eq!(v["model"]["velocity_frame"], "world");
    let r = reqwest::Client::new().delete(format!("{}/runs/{survey}/model", s.http)).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(get_json(&format!("{}/runs/{survey}/model", s.http)).await.0, 404);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_model_requests_name_the_field_and_change_nothing() {
    let s = TestServer::start(|_| {}).await;
    let run = create(&s.http, &turning_run("r", 120, 0.0)).await;
    let cases: Vec<(Value, &str)> = vec![
        (json!({}), "identify"),
        (json!({"identify": {}, "model": {}}), "identify"),
        (json!({"identify": {"structure": "white_box"}}), "identify.structure"),
        (json!({"identify": {"rate_hz": -1}}), "identify.rate_hz"),
        (json!({"identify": {"from_run": "0190c0de-0000-7000-8000-000000000000"}}), "identify.from_run"),
        (json!({"identify": {"colour": "red"}}), "identify"),
        (json!({"model": {"states": ["x"], "inputs": ["surge", "heave", "yaw_rate"], "dt": 0.5, "A": [[1, 2]], "B": [[0, 0, 0]]}}), "model.A"),
        (json!({"model": {"states": ["x"], "inputs": ["thrust"], "dt": 0.5, "A": [[1]], "B": [[0]]}}), "model.inputs"),
        (json!({"modle": {}}), "modle"),
    ];
    for (body, field) in cases {
        let (code, v) = put_model(&s.http, &run, &body).await;
        assert_eq!(code, 400, "{body}: {v}");
        assert!(v["field"].as_str().unwrap_or_default().starts_with(field), "{body}: field {} (want {field}): {v}", v["field"]);
    }
    assert_eq!(get_json(&format!("{}/runs/{run}/model", s.http)).await.0, 404, "nothing was stored");
    let (code, _) = put_model(&s.http, "0190c0de-0000-7000-8000-000000000001", &json!({"identify": {}})).await;
    assert_eq!(code, 404);
    // gRPC: INVALID_ARGUMENT naming the field.
    let mut c = s.grpc_client().await;
    let e = c
        .set_run_model(pb::SetRunModelRequest { run_id: run.clone(), request_json: json!({"identify": {"structure": 3}}).to_string() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), tonic::Code::InvalidArgument);
    assert_eq!(e.metadata().get("x-field").unwrap().to_str().unwrap(), "identify.structure");
    s.stop().await;
}
