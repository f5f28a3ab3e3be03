//! The `smoothing-spline` process over real sockets (port 0, embedded store): on its own on a
//! run and on an inline problem, in an `sdpgd` job's `compare` beside the sonar-SLAM baseline,
//! its process description, and the `estimate` CLI's local method.

mod common;

use std::process::Command;
use std::time::Duration;

use common::straight::*;
use common::*;
use rand::{Rng, SeedableRng};
use sdpgd_server::runs::{Frame, GroundTruth, InputKind, Run, Stream};
use serde_json::{Value, json};

/// Half-width of the uniform range noise, m (std = A / √3 ≈ 0.087 m).
const NOISE: f64 = 0.15;

/// A 40 s straight run north at 1 m/s over the known seabed, the beam ranges with seeded
/// uniform noise at 5 Hz; the ground truth keeps the noise-free ranges.
fn noisy_run(name: &str, seed: u64) -> Run {
    let dur = 40.0;
    let t_dvl = times(5.0, dur);
    let t_att = times(10.0, dur);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let truth: Vec<Vec<f64>> = t_dvl.iter().map(|&t| vec![range_at(t)]).collect();
    let noisy: Vec<Vec<f64>> = truth.iter().map(|r| vec![r[0] + NOISE * (2.0 * rng.random::<f64>() - 1.0)]).collect();
    Run {
        name: name.into(),
        frame: Frame::Ned,
        input_kind: Some(InputKind::VelocityCommand),
        inputs: Some(Stream::new(&["surge", "heave", "yaw_rate"], t_att.clone(), t_att.iter().map(|_| vec![SPEED, 0.0, 0.0]).collect())),
        dvl_velocity: Some(Stream::new(&["u", "v", "w"], t_dvl.clone(), t_dvl.iter().map(|_| vec![SPEED, 0.0, 0.0]).collect())),
        ranges: Some(Stream::new(&["beam0"], t_dvl.clone(), noisy)),
        attitude: Some(Stream::new(&["roll", "pitch", "yaw"], t_att.clone(), t_att.iter().map(|_| vec![0.0, 0.0, 0.0]).collect())),
        depth: Some(Stream::new(&["depth"], t_dvl.clone(), t_dvl.iter().map(|_| vec![DEPTH]).collect())),
        ground_truth: Some(GroundTruth {
            position: Some(Stream::new(&["x", "y", "z"], t_dvl.clone(), t_dvl.iter().map(|&t| vec![SPEED * t, 0.0, DEPTH]).collect())),
            ranges: Some(Stream::new(&["beam0"], t_dvl.clone(), truth)),
            ..GroundTruth::default()
        }),
        model: Some(model(0.5)),
        ..Run::default()
    }
}

async fn create_run(http: &str, run: &Run) -> String {
    let r = reqwest::Client::new().post(format!("{http}/runs")).json(run).send().await.unwrap();
    assert_eq!(r.status(), 201);
    r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string()
}

async fn run_job(http: &str, process: &str, body: &Value) -> Value {
    let (st, _, v) = submit(http, process, body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(http, &id, Duration::from_secs(240)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (st, res) = get_json(&format!("{http}/jobs/{id}/results")).await;
    assert_eq!(st, 200, "{res}");
    res
}

fn column(m: &Value, j: usize) -> Vec<f64> {
    m.as_array().unwrap().iter().map(|r| r[j].as_f64().unwrap_or(f64::NAN)).collect()
}

fn rmse(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
}

/// The depth row of a spline document against the noise-free range and against the raw range.
fn depth_scores(doc: &Value, results: &Value, run: &Run) -> (f64, f64) {
    let times: Vec<f64> = serde_json::from_value(results["times"].clone()).unwrap();
    let rows: Vec<String> = serde_json::from_value(results["row_names"].clone()).unwrap();
    let d = rows.iter().position(|r| r == "depth").expect("a depth row");
    let offset = results["depth_offset"].as_f64().unwrap();
    let spline: Vec<f64> = column(&doc["predicted"], d).iter().map(|v| v + offset).collect();
    assert_eq!(spline.len(), times.len());
    // Recorded sampling: the sample times are the beam's own, so the raw range is the sample itself.
    let beam = run.ranges.as_ref().unwrap();
    let raw: Vec<f64> = times.iter().map(|t| beam.values[beam.t.iter().position(|x| (x - t).abs() < 1e-9).unwrap()][0].unwrap()).collect();
    let truth: Vec<f64> = times.iter().map(|&t| range_at(t)).collect();
    (rmse(&spline, &truth), rmse(&raw, &truth))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_smoothing_spline_runs_alone_and_in_compare_without_the_truth() {
    let s = TestServer::start(|_| {}).await;
    let (map, test) = (noisy_run("spline map", 1), noisy_run("spline test", 2));
    let map_id = create_run(&s.http, &map).await;
    let test_id = create_run(&s.http, &test).await;

    // Alone on the run: every row smoothed, λ and σ chosen by the marginal likelihood.
    let res = run_job(&s.http, "smoothing-spline", &json!({"inputs": {"run": test_id}})).await;
    assert_eq!(res["method"], "smoothing-spline");
    let rows = res["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3, "rows x, y, depth: {res}");
    let depth_fit = rows.iter().find(|r| r["row"] == "depth").unwrap();
    assert!(depth_fit["criterion"].as_str().unwrap().contains("marginal likelihood"), "{depth_fit}");
    assert!(!depth_fit["criterion"].as_str().unwrap().contains("truth"), "{depth_fit}");
    assert!(depth_fit["lambda"].as_f64().unwrap() > 0.0);
    let sigma = depth_fit["sigma"].as_f64().unwrap();
    let true_std = NOISE / 3f64.sqrt();
    assert!((sigma / true_std - 1.0).abs() < 0.2, "σ {sigma} vs the noise's std {true_std}");
    let (spline, raw) = depth_scores(&res, &res, &test);
    assert!(spline < 0.6 * raw, "spline {spline} vs raw {raw}");
    let std = column(&res["predicted_std"], 2);
    assert!(std.iter().all(|v| *v > 0.0 && *v < sigma), "posterior std within (0, σ)");

    // In compare beside SDP-GD and the sonar-SLAM baseline: the same document.
    let body = json!({"inputs": {"run": test_id, "map_run": map_id}, "compare": ["smoothing-spline", "sonar-slam"]});
    let both = run_job(&s.http, "sdpgd", &body).await;
    let c = &both["compare"]["smoothing-spline"];
    assert_eq!(without_timings(c), without_timings(&json!({"predicted": res["predicted"], "predicted_std": res["predicted_std"], "rows": res["rows"]})));
    assert!(both["compare"]["sonar-slam"]["ranges"].is_array());
    let (in_compare, _) = depth_scores(c, &both, &test);
    assert!((in_compare - spline).abs() < 1e-12);

    // The description lists its outputs; an output it does not make is refused naming it.
    let (st, d) = get_json(&format!("{}/processes/smoothing-spline", s.http)).await;
    assert_eq!(st, 200);
    for o in ["predicted", "predicted_std", "rows"] {
        assert!(d["outputs"][o].is_object(), "{o}: {d}");
    }
    let (st, _, e) = submit(&s.http, "smoothing-spline", &json!({"inputs": {"run": test_id}, "outputs": {"theta": {}}}), None).await;
    assert_eq!(st, 400, "{e}");
    assert!(e.to_string().contains("outputs.theta"), "{e}");
    let (st, _, e) = submit(&s.http, "sdpgd", &json!({"inputs": {"run": test_id}, "compare": ["smoothing-spline", "smoothing-spline"]}), None).await;
    assert_eq!(st, 400, "{e}");
    assert!(e.to_string().contains("compare[1]"), "{e}");

    // On an inline problem: the steps as time; `response: document` selects outputs.
    let problem = synthetic_problem(3, 40);
    let inline = run_job(&s.http, "smoothing-spline", &json!({"inputs": {"problem": problem}, "outputs": {"predicted": {}}})).await;
    let p = inline["predicted"].as_array().expect("the selected output");
    assert_eq!(p.len(), 40);
    assert!(inline.get("rows").is_none(), "only the selected output: {inline}");
    s.stop().await;
}

#[test]
fn estimate_runs_the_smoothing_spline_on_a_problem_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("p.json");
    std::fs::write(&file, synthetic_problem(4, 30).to_string()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sdpgd-server")).args(["estimate"]).arg(&file).args(["--method", "smoothing-spline"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["method"], "smoothing-spline");
    assert_eq!(v["predicted"].as_array().unwrap().len(), 30);
    assert!(v["rows"][0]["lambda"].as_f64().unwrap() > 0.0);

    // Too few valid samples: a bad-input exit naming the row.
    let mut short = synthetic_problem(4, 3);
    short["measurements"] = json!([[1.0, 2.0], [1.5, 2.5], [2.0, 3.0]]);
    std::fs::write(&file, short.to_string()).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sdpgd-server")).args(["estimate"]).arg(&file).args(["--method", "smoothing-spline"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("row 0"), "{}", String::from_utf8_lossy(&out.stderr));
}
