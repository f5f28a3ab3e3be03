//! End to end on an embedded server (loopback only): simulate → create runs → submit over REST
//! and over gRPC → follow → score against ground truth.

use sdpgd_client::api::{Api, Protocol};
use sdpgd_client::demo::{DemoOptions, EmbeddedServer, demo_runs};
use sdpgd_client::jobs::{self, JobSpec};
use sdpgd_client::score;

async fn solve_and_score(api: &mut Api, noise: f64, seed: u64) -> Vec<score::MethodScores> {
    let o = DemoOptions { duration: 40.0, noise, seed, ..Default::default() };
    let (map, test) = demo_runs(&o).unwrap();
    let map_id = jobs::upload(api, &map.run).await.unwrap();
    let test_id = jobs::upload(api, &test.run).await.unwrap();
    let spec = JobSpec { compare: vec!["sonar-slam".into()], ..Default::default() };
    let job = jobs::submit(api, "sdpgd", &jobs::execute_body(&test_id, Some(&map_id), &spec)).await.unwrap();
    jobs::follow(api, &job, true).await.unwrap();
    // A late watcher gets every past event again, numbered 1, 2, 3, ... and ending terminal.
    let mut seqs = Vec::new();
    let mut last_terminal = false;
    api.watch(&job, 0, |ev| {
        seqs.push(ev.sequence);
        last_terminal = ev.is_terminal();
    })
    .await
    .unwrap();
    assert!(!seqs.is_empty() && last_terminal, "replay ends with the terminal status");
    assert_eq!(seqs, (1..=seqs.len() as u64).collect::<Vec<_>>(), "no gaps or duplicates");
    let results = api.results(&job).await.unwrap();
    let (scores, _) = score::score_results(&test.run, &results, 0).unwrap();
    scores
}

fn get<'a>(s: &'a [score::MethodScores], name: &str) -> &'a score::MethodScores {
    s.iter().find(|m| m.method == name).unwrap_or_else(|| panic!("no {name} in {s:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sdpgd_beats_the_measurement_noise_over_both_protocols() {
    let server = EmbeddedServer::start().await.unwrap();
    for (protocol, url, noise) in [(Protocol::Rest, server.http_url.clone(), 0.5), (Protocol::Grpc, server.grpc_url.clone(), 1.0)] {
        let mut api = Api::connect(&url, protocol).await.unwrap();
        let s = solve_and_score(&mut api, noise, 3).await;
        let sdpgd = get(&s, "sdpgd (C_k x̄_k)");
        let raw = get(&s, "raw measurement");
        let rmse = sdpgd.rmse_depth.unwrap();
        assert!(rmse < noise, "{protocol:?} σ = {noise}: SDP-GD depth RMSE {rmse} not below σ\n{}", score::table(&s));
        assert!(rmse < raw.rmse_depth.unwrap(), "{protocol:?}: not better than the raw measurement\n{}", score::table(&s));
        // The raw measurement's error is the requested noise (sanity of the scoring itself).
        let raw_rmse = raw.rmse_depth.unwrap();
        assert!((raw_rmse - noise).abs() < 0.25 * noise, "raw measurement RMSE {raw_rmse} for σ = {noise}");
        // Positions: dead reckoning over 40 s of a noise-free DVL stays within decimetres.
        assert!(sdpgd.rmse_x.unwrap() < 0.5 && sdpgd.rmse_y.unwrap() < 0.5, "{}", score::table(&s));
        assert!(get(&s, "sonar-slam").rmse_depth.is_some());
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_runs_are_refused_with_the_field() {
    let server = EmbeddedServer::start().await.unwrap();
    let mut api = Api::connect(&server.http_url, Protocol::Rest).await.unwrap();
    let o = DemoOptions { duration: 5.0, ..Default::default() };
    let (mut run, _) = demo_runs(&o).map(|(a, b)| (a.run, b)).unwrap();
    run.name = String::new();
    let err = api.create_run(&run).await.unwrap_err();
    let refusal = err.downcast_ref::<sdpgd_client::api::ApiRefusal>().expect("a typed refusal");
    assert!(refusal.status.starts_with('4'), "{refusal:?}");
    assert!(refusal.detail.contains("name") || refusal.field.as_deref() == Some("name"), "{refusal:?}");
    server.stop().await.unwrap();
}

/// Identify the vehicle model from a simulated chirp run, store it with a survey run over both
/// protocols, and solve with it (what `sdpgd submit --model-from` does).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_identified_from_a_chirp_run_is_stored_and_solved_with() {
    use sdpgd_client::sim::{self, SimConfig, mission::{DepthHold, Mission}};
    let server = EmbeddedServer::start().await.unwrap();
    let chirp = sim::simulate(&SimConfig {
        seed: 5,
        duration: 120.0,
        mission: Mission::chirp(),
        depth_hold: DepthHold { enabled: false, ..Default::default() },
        name: Some("chirp".into()),
        ..Default::default()
    })
    .unwrap()
    .run;
    let (_, survey) = demo_runs(&DemoOptions { duration: 30.0, seed: 6, ..Default::default() }).unwrap();
    for (protocol, url, structure) in [(Protocol::Rest, server.http_url.clone(), "grey_box"), (Protocol::Grpc, server.grpc_url.clone(), "black_box")] {
        let mut api = Api::connect(&url, protocol).await.unwrap();
        let chirp_id = jobs::upload(&mut api, &chirp).await.unwrap();
        let run_id = jobs::upload(&mut api, &survey.run).await.unwrap();
        let m = api.set_run_model(&run_id, &serde_json::json!({"identify": {"from_run": chirp_id, "structure": structure}})).await.unwrap();
        assert_eq!(m["identified_from"], chirp_id.as_str(), "{protocol:?}");
        assert_eq!(m["identification"]["stable"], true, "{protocol:?}: {}", m["identification"]);
        assert_eq!(m["identification"]["velocity_frame"], "body");
        let val = m["identification"]["validation"]["fit_percent"].as_array().unwrap();
        assert!(val[0].as_f64().unwrap() > 90.0 && val[1].as_f64().unwrap() > 90.0, "{protocol:?} validation fit {val:?}");
        let job = jobs::submit(&mut api, "sdpgd", &jobs::execute_body(&run_id, None, &JobSpec::default())).await.unwrap();
        jobs::follow(&mut api, &job, true).await.unwrap();
        let results = api.results(&job).await.unwrap();
        assert_eq!(results["built"]["model"], m["model"], "{protocol:?}: the job used the stored model");
        let (scores, _) = score::score_results(&survey.run, &results, 0).unwrap();
        let sdpgd = get(&scores, "sdpgd (C_k x̄_k)");
        assert!(sdpgd.rmse_depth.unwrap() < 0.5, "{protocol:?}\n{}", score::table(&scores));
    }
    server.stop().await.unwrap();
}
