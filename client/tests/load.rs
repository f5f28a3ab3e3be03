//! `sdpgd load` against a real embedded server (loopback sockets, embedded store): closed and
//! open loop over both protocols, a mix of sizes and processes, bounded loops, and a report
//! whose counts add up.

use sdpgd_client::api::Protocol;
use sdpgd_client::demo::EmbeddedServer;
use sdpgd_client::load::{LoadOptions, run_load};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_and_open_loop_over_both_protocols() {
    let server = EmbeddedServer::start().await.unwrap();
    // Closed loop, REST, a mix of two sizes and two processes: every pair is run.
    let o = LoadOptions {
        server: server.http_url.clone(),
        protocol: Protocol::Rest,
        concurrency: 3,
        jobs: 8,
        duration_s: 120.0,
        run_lengths: vec![15.0, 25.0],
        processes: vec!["sdpgd".into(), "sonar-slam".into()],
        max_steps: Some(20),
        ..Default::default()
    };
    let r = run_load(&o).await.unwrap();
    assert_eq!((r.submitted, r.succeeded), (8, 8), "{r:?}");
    assert!(r.errors.is_empty(), "{:?}", r.errors);
    assert_eq!((r.submit_latency_s.n, r.completion_latency_s.n), (8, 8));
    let kinds: Vec<&String> = r.completion_by_kind.keys().collect();
    assert_eq!(kinds, ["sdpgd/15s", "sdpgd/25s", "sonar-slam/15s", "sonar-slam/25s"], "{kinds:?}");
    assert!(r.completion_by_kind.values().all(|p| p.n == 2));
    let (p50, max) = (r.completion_latency_s.p50.unwrap(), r.completion_latency_s.max.unwrap());
    assert!(p50 <= max && r.submit_latency_s.max.unwrap() <= max);
    assert!(r.throughput_per_s > 0.0 && (r.throughput_per_s - 8.0 / r.wall_s).abs() < 1e-9);
    assert!(!r.queue_depth.is_empty() && !r.running.is_empty(), "sampled at least once");

    // Open loop over gRPC at 4 jobs/s, bounded by `jobs`.
    let o = LoadOptions { server: server.grpc_url.clone(), protocol: Protocol::Grpc, concurrency: 4, jobs: 4, rate: Some(4.0), run_lengths: vec![15.0], max_steps: Some(20), ..Default::default() };
    let r = run_load(&o).await.unwrap();
    assert_eq!(r.mode, "open@4/s");
    assert_eq!(r.submitted, 4);
    assert_eq!(r.succeeded + r.errors.values().sum::<usize>(), 4, "{r:?}");
    assert!(!r.queue_depth.is_empty(), "the queue is sampled over gRPC too");

    // Bounded in time: a 1 s budget stops a closed loop long before 1000 jobs.
    let o = LoadOptions { server: server.http_url.clone(), concurrency: 1, jobs: 1000, duration_s: 1.0, run_lengths: vec![15.0], max_steps: Some(20), ..Default::default() };
    let t0 = std::time::Instant::now();
    let r = run_load(&o).await.unwrap();
    assert!(r.submitted < 1000 && r.succeeded >= 1, "{r:?}");
    assert!(t0.elapsed().as_secs_f64() < 60.0);

    // Bad options name the field.
    let bad = LoadOptions { processes: vec!["nope".into()], ..o.clone() };
    assert!(run_load(&bad).await.unwrap_err().to_string().contains("processes"));
    server.stop().await.unwrap();
}

/// Against a server that requires a bearer token: without it every submission is refused
/// (401 / UNAUTHENTICATED, counted as errors), with `token` (`--token`, `SDPGD_AUTH_TOKEN`)
/// every job runs, over both protocols.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_bearer_token_is_sent_over_both_protocols() {
    let server = EmbeddedServer::start_with(|c| c.auth_token = Some("s3cret".into())).await.unwrap();
    for (protocol, url) in [(Protocol::Rest, server.http_url.clone()), (Protocol::Grpc, server.grpc_url.clone())] {
        let base = LoadOptions { server: url, protocol, concurrency: 1, jobs: 2, run_lengths: vec![15.0], max_steps: Some(20), ..Default::default() };
        let refused = run_load(&base).await;
        assert!(refused.is_err() || refused.as_ref().unwrap().succeeded == 0, "{protocol:?} without a token: {refused:?}");
        let r = run_load(&LoadOptions { token: Some("s3cret".into()), ..base.clone() }).await.unwrap();
        assert_eq!((r.submitted, r.succeeded), (2, 2), "{protocol:?} with the token: {r:?}");
        assert!(r.errors.is_empty(), "{:?}", r.errors);
        let mut wrong = sdpgd_client::api::Api::connect_with_token(&base.server, protocol, Some("wrong")).await.unwrap();
        let e = wrong.count_jobs("accepted").await.unwrap_err();
        let refusal = e.downcast_ref::<sdpgd_client::api::ApiRefusal>().expect("a typed refusal");
        assert!(refusal.status == "401" || refusal.status.to_lowercase().contains("unauthenticated"), "{protocol:?}: {refusal:?}");
    }
    server.stop().await.unwrap();
}
