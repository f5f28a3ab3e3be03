//! The sonar-SLAM baseline on a problem file's `navigation` block: the `estimate` CLI and the
//! service's `sonar-slam` / `sonar-slam-prefiltered` processes on an inline problem (real
//! sockets, embedded store).

mod common;

use std::process::Command;
use std::time::Duration;

use common::*;
use serde_json::{Value, json};

/// A problem file with a navigation block (map leg and a test leg 0.3 m beside it, range noise
/// 0.2 m) and the test leg's noise-free ranges.
fn problem_with_navigation(seed: u64, n: usize) -> (Value, Vec<f64>) {
    let (pair, truth) = estimator::testing::survey_navigation_pair(seed, n, 0.2);
    let mut v = synthetic_problem(seed, 8);
    v["navigation"] = estimator::format::navigation_to_json(&pair);
    (v, truth)
}

fn rmse(v: &Value, truth: &[f64]) -> f64 {
    let r: Vec<f64> = v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    assert_eq!(r.len(), truth.len());
    (r.iter().zip(truth).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / truth.len() as f64).sqrt()
}

fn estimate(file: &std::path::Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_sdpgd-server")).arg("estimate").arg(file).args(args).output().unwrap()
}

#[test]
fn estimate_runs_the_sonar_slam_baseline_on_the_navigation_block() {
    let dir = tempfile::tempdir().unwrap();
    let (problem, truth) = problem_with_navigation(11, 200);
    let file = dir.path().join("p.json");
    std::fs::write(&file, problem.to_string()).unwrap();

    let out = estimate(&file, &["--method", "sonar-slam"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let raw: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(raw["method"], "sonar-slam");
    assert_eq!(raw["filtered_map"], false);
    assert_eq!(raw["positions"].as_array().unwrap().len(), 200);
    let e_raw = rmse(&raw["ranges"], &truth);

    let out = estimate(&file, &["--method", "sonar-slam", "--prefilter"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let filtered: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(filtered["filtered_map"], true);
    assert_eq!(filtered["settings"]["prefilter"], true);
    let e_filtered = rmse(&filtered["ranges"], &truth);
    // The map's noise is 0.2 m; the nearest-point lookup carries it over, the low-passed map
    // (0.1 Hz cutoff at 1 m/s on a seabed with a 44 m wavelength) removes most of it.
    assert!(e_raw > 0.1 && e_raw < 0.4, "raw-map RMSE {e_raw}");
    assert!(e_filtered < 0.6 * e_raw, "pre-filtered {e_filtered} vs raw {e_raw}");

    // The other methods still solve the same file.
    let out = estimate(&file, &["--method", "smoother"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn estimate_sonar_slam_errors_name_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("plain.json");
    std::fs::write(&plain, synthetic_problem(2, 8).to_string()).unwrap();
    let out = estimate(&plain, &["--method", "sonar-slam"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("`navigation`"), "{}", String::from_utf8_lossy(&out.stderr));

    let (mut bad, _) = problem_with_navigation(2, 20);
    bad["navigation"]["test"]["ranges"][3] = json!("deep");
    let file = dir.path().join("bad.json");
    std::fs::write(&file, bad.to_string()).unwrap();
    let out = estimate(&file, &["--method", "sonar-slam"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("navigation.test.ranges[3]"), "{}", String::from_utf8_lossy(&out.stderr));

    // A pre-filter cutoff above the map run's Nyquist frequency (0.5 Hz at 1 Hz) is a setting
    // checked against the data.
    let (mut high, _) = problem_with_navigation(2, 20);
    high["navigation"]["settings"] = json!({"prefilter_cutoff_hz": 0.7});
    std::fs::write(&file, high.to_string()).unwrap();
    let out = estimate(&file, &["--method", "sonar-slam", "--prefilter"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("prefilter_cutoff_hz"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_service_runs_both_baselines_on_an_inline_problem() {
    let s = TestServer::start(|_| {}).await;
    let (problem, truth) = problem_with_navigation(5, 150);
    let body = json!({"inputs": {"problem": problem}, "compare": ["sonar-slam-prefiltered"]});
    let (status, _, job) = submit(&s.http, "sonar-slam", &body, None).await;
    assert_eq!(status, 201, "{job}");
    let id = job["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(60)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (_, results) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    assert_eq!(results["method"], "sonar-slam");
    assert_eq!(results["filtered_map"], false);
    let pre = &results["compare"]["sonar-slam-prefiltered"];
    assert_eq!(pre["filtered_map"], true, "{results}");
    assert!(rmse(&pre["ranges"], &truth) < rmse(&results["ranges"], &truth));

    // The process list names both; bad baseline requests are 4xx naming the field.
    let (_, procs) = get_json(&format!("{}/processes", s.http)).await;
    let ids: Vec<&str> = procs["processes"].as_array().unwrap().iter().map(|p| p["id"].as_str().unwrap()).collect();
    assert!(ids.contains(&"sonar-slam-prefiltered"), "{ids:?}");
    for (body, code, field) in [
        (json!({"inputs": {"problem": synthetic_problem(1, 8)}}), 422, "inputs.run"),
        (json!({"inputs": {"run": "r1"}, "baseline": {"prefilter": true}}), 400, "baseline.prefilter"),
        (json!({"inputs": {"run": "r1", "map_run": "r2"}, "baseline": {"neighbours": 0}}), 400, "baseline.neighbours"),
        (json!({"inputs": {"run": "r1", "map_run": "r2"}, "baseline": {"kalman": {"dvl_noise_std": -1}}}), 400, "baseline.kalman.dvl_noise_std"),
    ] {
        let (status, _, err) = submit(&s.http, "sonar-slam", &body, None).await;
        assert_eq!(status, code, "{body} -> {err}");
        assert!(err.to_string().contains(field), "{body} -> {err}");
    }
    s.stop().await;
}
