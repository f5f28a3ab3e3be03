//! The browser view over real sockets (port 0): `/` negotiated between the page and JSON, the
//! compiled-in assets (no token needed, caching headers, CSP), and the profile fields the page
//! draws beside the reconstruction (measurement and truth on the seabed-z axis).
//! The page itself is tested in headless Chromium by `tests/browser/`.

mod common;

use std::time::Duration;

use common::straight::*;
use common::*;
use sdpgd_server::runs::{Frame, GroundTruth, InputKind, Run, Stream};
use serde_json::{Value, json};

async fn get(url: &str, accept: Option<&str>, token: Option<&str>) -> reqwest::Response {
    let mut r = reqwest::Client::new().get(url);
    if let Some(a) = accept {
        r = r.header("accept", a);
    }
    if let Some(t) = token {
        r = r.bearer_auth(t);
    }
    r.send().await.unwrap()
}

const BROWSER: &str = "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8";

#[tokio::test]
async fn a_browser_gets_the_page_at_the_root_and_the_assets_without_a_token() {
    let s = TestServer::start(|c| c.auth_token = Some("sesame".into())).await;
    let r = get(&format!("{}/", s.http), Some(BROWSER), None).await;
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    let csp = r.headers()["content-security-policy"].to_str().unwrap().to_string();
    assert!(csp.contains("default-src 'self'") && csp.contains("script-src 'self'"), "{csp}");
    let html = r.text().await.unwrap();
    assert!(html.contains(r#"<script type="module" src="/ui/app.js">"#), "{html}");
    // Every module the page imports is served, with its type and an ETag that revalidates.
    for f in ["app.js", "api.js", "jobs.js", "job.js", "runs.js", "profile.js", "map.js", "format.js", "style.css", "favicon.svg"] {
        let r = get(&format!("{}/ui/{f}", s.http), None, None).await;
        assert_eq!(r.status(), 200, "{f}");
        let ty = r.headers()["content-type"].to_str().unwrap().to_string();
        let want = if f.ends_with(".js") { "text/javascript" } else if f.ends_with(".css") { "text/css" } else { "image/svg+xml" };
        assert!(ty.starts_with(want), "{f}: {ty}");
        let etag = r.headers()["etag"].to_str().unwrap().to_string();
        let again = reqwest::Client::new().get(format!("{}/ui/{f}", s.http)).header("if-none-match", &etag).send().await.unwrap();
        assert_eq!(again.status(), 304, "{f}");
    }
    let r = get(&format!("{}/ui/nothing.js", s.http), None, None).await;
    assert_eq!(r.status(), 404);
    assert_eq!(r.headers()["content-type"], "application/problem+json");
    // The API itself still wants the token.
    assert_eq!(get(&format!("{}/jobs", s.http), None, None).await.status(), 401);
    s.stop().await;
}

#[tokio::test]
async fn api_clients_keep_the_json_landing_document() {
    let s = TestServer::start(|_| {}).await;
    for accept in [None, Some("application/json"), Some("*/*"), Some("application/json, text/html;q=0.5")] {
        let r = get(&format!("{}/", s.http), accept, None).await;
        let ty = r.headers().get("content-type").map(|v| v.to_str().unwrap().to_string()).unwrap_or_default();
        assert!(!ty.starts_with("text/html"), "Accept {accept:?} got {ty}");
    }
    let r = get(&format!("{}/?f=html", s.http), Some("application/json"), None).await;
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    let r = get(&format!("{}/?f=json", s.http), Some(BROWSER), None).await;
    assert!(!r.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    s.stop().await;
}

/// A 30 s straight run whose sonar reads the seabed plus a known error, with the true ranges.
fn run_with_truth() -> Run {
    let dur = 30.0;
    let t = times(5.0, dur);
    let err = |k: usize| 0.05 * ((k % 7) as f64 - 3.0);
    let measured: Vec<Vec<f64>> = t.iter().enumerate().map(|(k, &t)| vec![range_at(t) + err(k)]).collect();
    let truth: Vec<Vec<f64>> = t.iter().map(|&t| vec![range_at(t)]).collect();
    let t_att = times(10.0, dur);
    Run {
        name: "web profile".into(),
        frame: Frame::Ned,
        input_kind: Some(InputKind::VelocityCommand),
        inputs: Some(Stream::new(&["surge", "heave", "yaw_rate"], t_att.clone(), t_att.iter().map(|_| vec![SPEED, 0.0, 0.0]).collect())),
        dvl_velocity: Some(Stream::new(&["u", "v", "w"], t.clone(), t.iter().map(|_| vec![SPEED, 0.0, 0.0]).collect())),
        ranges: Some(Stream::new(&["beam0"], t.clone(), measured)),
        attitude: Some(Stream::new(&["roll", "pitch", "yaw"], t_att.clone(), t_att.iter().map(|_| vec![0.0, 0.0, 0.0]).collect())),
        depth: Some(Stream::new(&["depth"], t.clone(), t.iter().map(|_| vec![DEPTH]).collect())),
        ground_truth: Some(GroundTruth { ranges: Some(Stream::new(&["beam0"], t.clone(), truth)), ..GroundTruth::default() }),
        model: Some(model(0.5)),
        ..Run::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_profile_carries_the_measurement_and_the_truth_on_the_seabed_axis() {
    let s = TestServer::start(|_| {}).await;
    let r = reqwest::Client::new().post(format!("{}/runs", s.http)).json(&run_with_truth()).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let run = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    let body = json!({"inputs": {"run": run, "problem": {"rows": ["depth"]}}, "settings": {"warm_start": {"kind": "prior_mean"}, "posterior": true}});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(240)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (_, res) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    let p = &res["profile"];
    let n = p["t"].as_array().unwrap().len();
    let (m, tr) = (p["seabed_z_measured"].as_array().unwrap(), p["seabed_z_truth"].as_array().expect("truth"));
    assert_eq!((m.len(), tr.len()), (n, n));
    let num = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
    let (mut worst_truth, mut spread) = (0.0f64, 0.0f64);
    for k in 2..n - 2 {
        let t = num(&p["t"][k]);
        // Truth: the vehicle's depth plus the noise-free range, i.e. the seabed under the track.
        worst_truth = worst_truth.max((num(&tr[k]) - seabed(SPEED * t)).abs());
        // The measurement: the truth plus the sonar's error (±0.15 m, resampled to the steps).
        let e = num(&m[k]) - num(&tr[k]);
        assert!(e.abs() <= 0.16, "measured − truth = {e} at {k}");
        spread = spread.max(e.abs());
    }
    assert!(worst_truth < 1e-6 + 0.02, "truth off the seabed by {worst_truth}");
    assert!(spread > 0.05, "the measurement should differ from the truth (max {spread})");
    s.stop().await;
}
