//! `Api::watch` through an outage: the connection to the server breaks in the middle of a job's
//! event stream and the server stays unreachable (connections refused) for a while; the watch
//! reconnects with back-off, resumes after the last event it saw, and ends with the job's
//! terminal event — every event once, in order. Real sockets: a TCP proxy in front of an
//! embedded server that cuts the stream after its first event, closes its port, reopens it.

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use sdpgd_client::api::{Api, Protocol, WatchPolicy};
use sdpgd_client::demo::{DemoOptions, EmbeddedServer, demo_runs};
use sdpgd_client::jobs::{self, JobSpec};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// Counters of what the proxy saw.
#[derive(Default)]
struct Seen {
    connections: AtomicUsize,
}

/// Forward `port` to `upstream`. The first connection's reply is cut after the first SSE
/// event (the first blank line after the headers); the port is then closed for `outage` and
/// reopened, and everything after is forwarded whole.
async fn proxy(listener: TcpListener, upstream: std::net::SocketAddr, outage: Duration, seen: Arc<Seen>) {
    let port = listener.local_addr().unwrap();
    let (client, _) = listener.accept().await.unwrap();
    seen.connections.fetch_add(1, Ordering::SeqCst);
    drop(listener);
    forward_cut_after_first_event(client, upstream).await;
    tokio::time::sleep(outage).await;
    let listener = TcpListener::bind(port).await.expect("reopen the proxy port");
    loop {
        let Ok((client, _)) = listener.accept().await else { return };
        seen.connections.fetch_add(1, Ordering::SeqCst);
        tokio::spawn(async move {
            let server = TcpStream::connect(upstream).await.unwrap();
            let (mut cr, mut cw) = client.into_split();
            let (mut sr, mut sw) = server.into_split();
            let up = tokio::spawn(async move { tokio::io::copy(&mut cr, &mut sw).await });
            let _ = tokio::io::copy(&mut sr, &mut cw).await;
            up.abort();
        });
    }
}

async fn forward_cut_after_first_event(client: TcpStream, upstream: std::net::SocketAddr) {
    let server = TcpStream::connect(upstream).await.unwrap();
    let (mut cr, mut cw) = client.into_split();
    let (mut sr, mut sw) = server.into_split();
    let up = tokio::spawn(async move { tokio::io::copy(&mut cr, &mut sw).await });
    let mut seen: Vec<u8> = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        let n = sr.read(&mut buf).await.unwrap();
        assert!(n > 0, "the server closed before its first event");
        seen.extend_from_slice(&buf[..n]);
        let Some(headers_end) = seen.windows(4).position(|w| w == b"\r\n\r\n") else { continue };
        let body = &seen[headers_end + 4..];
        if let Some(event_end) = body.windows(2).position(|w| w == b"\n\n") {
            let upto = headers_end + 4 + event_end + 2;
            cw.write_all(&seen[..upto]).await.unwrap();
            break;
        }
    }
    up.abort();
    // Dropping both halves resets the connection mid-body.
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_watch_resumes_through_an_outage_and_ends_with_the_terminal_event() {
    let server = EmbeddedServer::start().await.unwrap();
    let upstream: std::net::SocketAddr = server.http_url.trim_start_matches("http://").parse().unwrap();
    let mut direct = Api::connect(&server.http_url, Protocol::Rest).await.unwrap();
    let (map, test) = demo_runs(&DemoOptions { duration: 20.0, noise: 0.1, seed: 5, ..Default::default() }).unwrap();
    let _ = map;
    let run = jobs::upload(&mut direct, &test.run).await.unwrap();
    let job = jobs::submit(&mut direct, "sdpgd", &jobs::execute_body(&run, None, &JobSpec::default())).await.unwrap();

    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let proxy_url = format!("http://{}", listener.local_addr().unwrap());
    let seen = Arc::new(Seen::default());
    let outage = Duration::from_millis(1500);
    tokio::spawn(proxy(listener, upstream, outage, seen.clone()));

    let mut watcher = Api::connect(&proxy_url, Protocol::Rest).await.unwrap();
    let policy = WatchPolicy { outage_deadline: Duration::from_secs(30), first_pause: Duration::from_millis(100), max_pause: Duration::from_millis(400) };
    let mut seqs = Vec::new();
    let mut terminal_status = None;
    let t0 = std::time::Instant::now();
    watcher
        .watch_with(&job, 0, &policy, |ev| {
            seqs.push(ev.sequence);
            if ev.is_terminal() {
                terminal_status = ev.data.get("status").and_then(|s| s.as_str()).map(str::to_string);
            }
        })
        .await
        .expect("the watch must survive the outage");
    assert!(t0.elapsed() >= outage, "the watch ended before the outage was over: it cannot have seen it");
    assert!(seen.connections.load(Ordering::SeqCst) >= 2, "no reconnect through the proxy");
    assert_eq!(terminal_status.as_deref(), Some("successful"));
    assert_eq!(seqs, (1..=seqs.len() as u64).collect::<Vec<_>>(), "every event once, in order: {seqs:?}");

    // A refusal that is not an outage fails at once: an unknown job.
    let t1 = std::time::Instant::now();
    let err = direct.watch_with("no-such-job", 0, &policy, |_| {}).await.unwrap_err();
    assert!(t1.elapsed() < Duration::from_secs(5), "an unknown job was retried: {err:#}");
    server.stop().await.unwrap();
}
