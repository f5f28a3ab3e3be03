//! A full disk (issue #12): the `sdpgd-server` binary with its embedded store on an 8 MiB tmpfs,
//! the disk filled while jobs are submitted, then freed. The server must not crash, must say it
//! is not ready while the disk is full, must answer every submission with a job (201) or a clear
//! refusal (a problem document, 503), and must lose none of the jobs it accepted — also across a
//! restart. Skips with a message where a tmpfs cannot be mounted (needs root or CAP_SYS_ADMIN).

mod common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use serde_json::{Value, json};

struct Tmpfs(PathBuf);

impl Tmpfs {
    fn mount(dir: &Path, size: &str) -> Option<Tmpfs> {
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        ok.then(|| Tmpfs(dir.to_path_buf()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

fn start(dir: &Path) -> ServerProcess {
    spawn_server(dir, &[("SDPGD_MIN_FREE_BYTES", &(1u64 << 20).to_string())])
}

async fn ready(http: &str) -> u16 {
    reqwest::get(format!("{http}/readyz")).await.map(|r| r.status().as_u16()).unwrap_or(0)
}

async fn wait_ready_status(http: &str, want: u16, timeout: Duration) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if ready(http).await == want {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    false
}

/// Fill the file system of `dir` with a filler file until it refuses a write.
fn fill(dir: &Path) -> PathBuf {
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let block = vec![0x5au8; 64 << 10];
    while f.write_all(&block).and_then(|_| f.sync_data()).is_ok() {}
    // The last partial block may have landed; the disk is full now.
    path
}

fn job(i: u64) -> Value {
    json!({"inputs": {"problem": synthetic_problem(i, 12)}})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_is_not_ready_refuses_clearly_and_loses_no_accepted_job() {
    let base = tempfile::tempdir().unwrap();
    let dir = base.path().join("data");
    std::fs::create_dir(&dir).unwrap();
    let Some(_tmpfs) = Tmpfs::mount(&dir, "8m") else {
        eprintln!("SKIPPED: cannot mount a tmpfs here (needs root or CAP_SYS_ADMIN); the full-disk behaviour is not tested");
        return;
    };
    let mut p = start(&dir);
    assert!(wait_ready_status(&p.http, 200, Duration::from_secs(20)).await, "ready on an empty disk");
    let mut accepted = Vec::new();
    for i in 0..3 {
        let (st, _, v) = submit(&p.http, "smoother", &job(i), None).await;
        assert_eq!(st, 201, "{v}");
        accepted.push(v["jobID"].as_str().unwrap().to_string());
    }
    for id in &accepted {
        assert_eq!(wait_terminal(&p.http, id, Duration::from_secs(60)).await["status"], "successful");
    }

    // The disk fills up.
    let filler = fill(&dir);
    assert!(wait_ready_status(&p.http, 503, Duration::from_secs(10)).await, "not ready on a full disk");
    let body: Value = reqwest::get(format!("{}/readyz", p.http)).await.unwrap().json().await.unwrap_or(Value::Null);
    let said = body.to_string().to_lowercase();
    assert!(said.contains("disk") || said.contains("space") || said.contains("full") || said.contains("write"), "readyz says why: {body}");
    let mut refused = 0;
    for i in 10..20 {
        let (st, _, v) = submit(&p.http, "smoother", &job(i), None).await;
        match st {
            201 => accepted.push(v["jobID"].as_str().unwrap().to_string()),
            503 | 507 => {
                if refused == 0 {
                    eprintln!("full disk, first refusal: {st} {v}");
                }
                refused += 1;
                assert!(v["detail"].as_str().is_some_and(|d| !d.is_empty()), "a refusal is a problem document that says why: {v}");
            }
            _ => panic!("a submission on a full disk is a job or a clear refusal, not {st}: {v}"),
        }
        assert!(p.child.try_wait().unwrap().is_none(), "the server is still running");
    }
    assert!(refused > 0, "a full disk refuses some submissions");
    eprintln!("full disk: {} of 10 submissions accepted, {refused} refused", 10 - refused);

    // Space comes back: ready again, and every accepted job ends successfully.
    std::fs::remove_file(&filler).unwrap();
    assert!(wait_ready_status(&p.http, 200, Duration::from_secs(20)).await, "ready again once space is back");
    for id in &accepted {
        let done = wait_terminal(&p.http, id, Duration::from_secs(120)).await;
        assert_eq!(done["status"], "successful", "{done}");
    }
    let (st, _, v) = submit(&p.http, "smoother", &job(99), None).await;
    assert_eq!(st, 201, "new jobs are taken again: {v}");
    accepted.push(v["jobID"].as_str().unwrap().to_string());
    wait_terminal(&p.http, accepted.last().unwrap(), Duration::from_secs(60)).await;

    // Nothing accepted was lost: after a restart every job is there with its result.
    drop(p);
    let p = start(&dir);
    assert!(wait_ready_status(&p.http, 200, Duration::from_secs(20)).await);
    for id in &accepted {
        let (st, r) = get_json(&format!("{}/jobs/{id}/results", p.http)).await;
        assert_eq!(st, 200, "job {id} kept its result: {r}");
    }
}
