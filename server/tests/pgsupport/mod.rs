//! Helpers for the PostgreSQL tests: a fresh database per test (dropped at the end), the
//! skip-or-fail rule when PostgreSQL is absent, server processes on one database, a TCP proxy
//! that can cut a replica off from the database, and a timestamping SSE reader.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures::StreamExt;
use serde_json::Value;
use sqlx::Connection;
use sqlx::postgres::PgConnection;

/// The administrative connection (database `test`); `SDPGD_TEST_POSTGRES_URL` overrides it.
pub fn admin_url() -> String {
    std::env::var("SDPGD_TEST_POSTGRES_URL").unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into())
}

/// Whether a missing PostgreSQL fails the test (`SDPGD_REQUIRE_POSTGRES=1`, set by CI).
pub fn required() -> bool {
    std::env::var("SDPGD_REQUIRE_POSTGRES").is_ok_and(|v| v == "1")
}

async fn admin() -> Result<PgConnection, String> {
    let url = admin_url();
    match tokio::time::timeout(Duration::from_secs(5), PgConnection::connect(&url)).await {
        Ok(Ok(c)) => Ok(c),
        Ok(Err(e)) => Err(format!("{e}")),
        Err(_) => Err("no answer within 5 s".into()),
    }
}

/// A database created for one test, dropped (with its connections) when this is dropped.
pub struct TestDb {
    pub name: String,
    /// `postgres://…/<name>`, direct.
    pub url: String,
}

impl TestDb {
    /// The URL of this database through another address (a proxy).
    pub fn url_via(&self, addr: SocketAddr) -> String {
        format!("postgres://postgres@{addr}/{}", self.name)
    }
}

/// A fresh database `sdpgd_t_<uuid>`, or `None` (after printing why) when PostgreSQL is not
/// reachable — unless `SDPGD_REQUIRE_POSTGRES=1`, then the test fails.
pub async fn fresh_db(test: &str) -> Option<TestDb> {
    let mut c = match admin().await {
        Ok(c) => c,
        Err(e) => {
            let msg = format!("PostgreSQL not reachable at {} ({e})", admin_url());
            if required() {
                panic!("{msg}, and SDPGD_REQUIRE_POSTGRES=1");
            }
            eprintln!("SKIPPED {test}: {msg}; set SDPGD_REQUIRE_POSTGRES=1 to make this a failure");
            return None;
        }
    };
    let name = format!("sdpgd_t_{}", uuid::Uuid::new_v4().simple());
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}"))).execute(&mut c).await.expect("CREATE DATABASE");
    let _ = c.close().await;
    let base = admin_url();
    let url = match base.rsplit_once('/') {
        Some((head, _)) => format!("{head}/{name}"),
        None => panic!("admin URL {base} has no database part"),
    };
    Some(TestDb { name, url })
}

impl Drop for TestDb {
    fn drop(&mut self) {
        let name = self.name.clone();
        // Async work in a destructor: a thread with its own runtime (works while panicking too).
        let _ = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("runtime");
            rt.block_on(async move {
                if let Ok(mut c) = admin().await {
                    let _ = sqlx::query(sqlx::AssertSqlSafe(format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"))).execute(&mut c).await;
                    let _ = c.close().await;
                }
            });
        })
        .join();
    }
}

/// A `sdpgd-server serve` process (killed with SIGKILL when dropped).
pub struct Replica {
    pub child: Child,
    pub http: String,
    pub grpc: String,
}

impl Replica {
    /// Start one on `database_url` with `workers` workers and a lease of `lease_s` seconds.
    pub fn start(database_url: &str, workers: usize, lease_s: f64, extra: &[(&str, &str)]) -> Replica {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_sdpgd-server"));
        cmd.arg("serve")
            .env_remove("SDPGD_DATA_DIR")
            .env("SDPGD_DATABASE_URL", database_url)
            .env("SDPGD_HTTP_ADDR", "127.0.0.1:0")
            .env("SDPGD_GRPC_ADDR", "127.0.0.1:0")
            .env("SDPGD_WORKERS", workers.to_string())
            .env("SDPGD_LEASE_S", lease_s.to_string())
            .env("SDPGD_SHUTDOWN_GRACE_S", "5")
            .env("OPENBLAS_NUM_THREADS", "1")
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        for (k, v) in extra {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().expect("start sdpgd-server");
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).expect("address line");
        let addrs: Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("bad address line {line:?}: {e}"));
        Replica {
            child,
            http: format!("http://{}", addrs["http"].as_str().unwrap()),
            grpc: format!("http://{}", addrs["grpc"].as_str().unwrap()),
        }
    }

    /// Wait until `/readyz` answers 200.
    pub async fn wait_ready(&self, timeout: Duration) {
        let t0 = Instant::now();
        loop {
            if let Ok(r) = reqwest::get(format!("{}/readyz", self.http)).await {
                if r.status() == 200 {
                    return;
                }
            }
            assert!(t0.elapsed() < timeout, "replica {} not ready after {timeout:?}", self.http);
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// SIGKILL.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM and wait (graceful shutdown).
    pub fn terminate(&mut self) {
        let _ = Command::new("kill").arg("-TERM").arg(self.child.id().to_string()).status();
        let _ = self.child.wait();
    }

    /// A counter of this replica's `/metrics`, summed over the label sets whose text contains `labels`.
    pub async fn counter(&self, name: &str, labels: &str) -> f64 {
        let text = reqwest::get(format!("{}/metrics", self.http)).await.expect("metrics").text().await.unwrap();
        text.lines()
            .filter(|l| l.starts_with(name) && l[name.len()..].starts_with(['{', ' ']) && l.contains(labels))
            .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
            .sum()
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        self.kill9();
    }
}

/// A TCP proxy in front of PostgreSQL. `cut` closes every proxied connection and refuses new
/// ones (accepts and closes them at once); `restore` forwards again. `cut_when_sent` arms a
/// tripwire: the proxy cuts by itself the moment a client sends given bytes, which are not
/// forwarded (the database never sees the statement that carries them).
pub struct Proxy {
    pub addr: SocketAddr,
    up: Arc<AtomicBool>,
    conns: Conns,
    tripwire: Tripwire,
    accept: tokio::task::JoinHandle<()>,
}

type Conns = Arc<Mutex<Vec<tokio::task::JoinHandle<()>>>>;
/// The armed pattern and whom to tell when it tripped.
type Tripwire = Arc<Mutex<Option<(Vec<u8>, tokio::sync::oneshot::Sender<Instant>)>>>;

fn cut_all(up: &AtomicBool, conns: &Conns) {
    up.store(false, Ordering::SeqCst);
    for h in conns.lock().unwrap().drain(..) {
        h.abort();
    }
}

impl Proxy {
    /// Listen on a free local port, forwarding to `upstream`.
    pub async fn start(upstream: SocketAddr) -> Proxy {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let up = Arc::new(AtomicBool::new(true));
        let conns: Conns = Arc::default();
        let tripwire: Tripwire = Arc::default();
        let accept = {
            let (up, conns, tripwire) = (up.clone(), conns.clone(), tripwire.clone());
            tokio::spawn(async move {
                loop {
                    let Ok((client, _)) = listener.accept().await else { return };
                    if !up.load(Ordering::SeqCst) {
                        drop(client);
                        continue;
                    }
                    let (up2, conns2, tripwire2) = (up.clone(), conns.clone(), tripwire.clone());
                    let h = tokio::spawn(async move {
                        if let Ok(server) = tokio::net::TcpStream::connect(upstream).await {
                            forward(client, server, &up2, &conns2, &tripwire2).await;
                        }
                    });
                    let mut c = conns.lock().unwrap();
                    c.retain(|h| !h.is_finished());
                    c.push(h);
                }
            })
        };
        Proxy { addr, up, conns, tripwire, accept }
    }

    /// Cut the database off: close the proxied connections, refuse new ones.
    pub fn cut(&self) {
        cut_all(&self.up, &self.conns);
    }

    /// Forward again.
    pub fn restore(&self) {
        self.up.store(true, Ordering::SeqCst);
    }

    /// Cut (as [`Proxy::cut`]) the moment a client sends `pattern`, once; the chunk holding it
    /// is dropped. The receiver gets the time of the cut.
    pub fn cut_when_sent(&self, pattern: &[u8]) -> tokio::sync::oneshot::Receiver<Instant> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        *self.tripwire.lock().unwrap() = Some((pattern.to_vec(), tx));
        rx
    }
}

/// Copy both ways; client → server chunk by chunk, watching for the tripwire's pattern (also
/// across two chunks).
async fn forward(client: tokio::net::TcpStream, server: tokio::net::TcpStream, up: &AtomicBool, conns: &Conns, tripwire: &Tripwire) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let (mut cr, mut cw) = client.into_split();
    let (mut sr, mut sw) = server.into_split();
    let down = async move {
        let _ = tokio::io::copy(&mut sr, &mut cw).await;
    };
    let upward = async move {
        let (mut buf, mut tail) = (vec![0u8; 64 * 1024], Vec::<u8>::new());
        loop {
            let n = match cr.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            };
            let mut seen = tail.clone();
            seen.extend_from_slice(&buf[..n]);
            let tripped = {
                let mut t = tripwire.lock().unwrap();
                let hit = t.as_ref().is_some_and(|(p, _)| seen.windows(p.len()).any(|w| w == p.as_slice()));
                if hit { t.take() } else { None }
            };
            if let Some((_, tx)) = tripped {
                cut_all(up, conns);
                let _ = tx.send(Instant::now());
                return;
            }
            if sw.write_all(&buf[..n]).await.is_err() {
                return;
            }
            let keep = seen.len().min(256);
            tail = seen[seen.len() - keep..].to_vec();
        }
    };
    tokio::select! {
        _ = down => {}
        _ = upward => {}
    }
}

impl Drop for Proxy {
    fn drop(&mut self) {
        self.accept.abort();
        self.cut();
    }
}

/// The PostgreSQL address of [`admin_url`] (host:port).
pub fn postgres_addr() -> SocketAddr {
    let url = admin_url();
    let rest = url.split_once('@').map(|(_, r)| r).unwrap_or(url.trim_start_matches("postgres://"));
    let hostport = rest.split('/').next().unwrap();
    use std::net::ToSocketAddrs;
    hostport.to_socket_addrs().expect("PostgreSQL address").next().expect("one address")
}

/// One SSE event and when it arrived.
#[derive(Clone, Debug)]
pub struct TimedSse {
    pub id: u64,
    pub event: String,
    pub data: Value,
    pub at: Instant,
}

/// Read a job's SSE stream until it ends, stamping each event with its arrival time.
pub async fn read_sse_timed(url: String, timeout: Duration) -> Vec<TimedSse> {
    let resp = reqwest::Client::new().get(&url).send().await.expect("sse");
    assert_eq!(resp.status(), 200, "{url}");
    let mut stream = resp.bytes_stream();
    let mut buf = String::new();
    let mut out = Vec::new();
    let deadline = Instant::now() + timeout;
    loop {
        let next = tokio::time::timeout_at(deadline.into(), stream.next()).await.unwrap_or_else(|_| panic!("sse {url} timed out"));
        let Some(chunk) = next else { break };
        let Ok(chunk) = chunk else { break };
        let at = Instant::now();
        buf.push_str(&String::from_utf8_lossy(&chunk));
        while let Some(pos) = buf.find("\n\n") {
            let block: String = buf[..pos].to_string();
            buf.drain(..pos + 2);
            if let Some(e) = super::common::parse_sse_block(&block) {
                out.push(TimedSse { id: e.id, event: e.event, data: e.data, at });
            }
        }
    }
    out
}
