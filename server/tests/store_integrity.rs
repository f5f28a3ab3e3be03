//! The embedded store refuses a damaged, emptied or replaced database at start-up, and its
//! readiness proves it can take writes. Each case damages a real SQLite file the way the fault
//! experiments did (truncation to zero bytes, a page of random bytes, a database from another
//! directory) and opens it again as the server does.

use std::io::{Seek, SeekFrom, Write};

use rand::{Rng, SeedableRng};
use sdpgd_server::config::StoreCheck;
use sdpgd_server::error::ApiError;
use sdpgd_server::model::{NewJob, now_ms};
use sdpgd_server::store::sqlite::{DB_FILE, MARKER_FILE, OpenOptions, SqliteStore};
use sdpgd_server::store::{InsertOutcome, JobStore, StoreError};
use serde_json::json;

fn job(i: usize) -> NewJob {
    // Requests of ~2 KiB, so that 60 jobs fill many pages of the jobs table.
    NewJob {
        id: format!("job-{i:03}"),
        process_id: "smoother".into(),
        request: json!({"inputs": {"pad": "x".repeat(2000), "i": i}}),
        request_hash: format!("h{i}"),
        idempotency_key: None,
        runs: vec![],
        created_ms: now_ms() + i as i64,
        request_id: None,
    }
}

/// A closed store with `n` jobs in `dir`.
async fn store_with_jobs(dir: &std::path::Path, n: usize) {
    let store = SqliteStore::open_dir(dir).await.expect("open");
    for i in 0..n {
        assert!(matches!(store.insert_job(job(i), 10_000).await.unwrap(), InsertOutcome::Inserted(..)));
    }
    store.close().await.unwrap();
}

fn expect_refused(r: Result<SqliteStore, StoreError>, needle: &str) -> String {
    match r {
        Ok(_) => panic!("the store opened; it must be refused ({needle})"),
        Err(StoreError::Corrupt(m)) => {
            assert!(m.contains(needle), "message {m:?} does not say {needle:?}");
            assert!(m.contains("backup"), "message {m:?} does not say what to do");
            m
        }
        Err(e) => panic!("refused as {e:?}, not as a damaged store"),
    }
}

#[tokio::test]
async fn a_store_truncated_to_zero_bytes_is_refused_not_started_empty() {
    let dir = tempfile::tempdir().unwrap();
    store_with_jobs(dir.path(), 30).await;
    assert!(dir.path().join(MARKER_FILE).exists(), "a new store writes its marker");
    std::fs::File::create(dir.path().join(DB_FILE)).unwrap(); // truncate
    expect_refused(SqliteStore::open_dir(dir.path()).await, "missing or empty");
    std::fs::remove_file(dir.path().join(DB_FILE)).unwrap();
    expect_refused(SqliteStore::open_dir(dir.path()).await, "missing or empty");
    // Removing the marker is the deliberate way to start over.
    std::fs::remove_file(dir.path().join(MARKER_FILE)).unwrap();
    let s = SqliteStore::open_dir(dir.path()).await.expect("a deliberately new store opens");
    assert!(s.get_job("job-000").await.unwrap().is_none());
}

#[tokio::test]
async fn a_database_from_another_directory_is_refused() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    store_with_jobs(a.path(), 3).await;
    store_with_jobs(b.path(), 1).await;
    std::fs::copy(b.path().join(DB_FILE), a.path().join(DB_FILE)).unwrap();
    expect_refused(SqliteStore::open_dir(a.path()).await, "is not this data directory's store");
}

#[tokio::test]
async fn a_page_of_random_bytes_fails_the_integrity_check() {
    let dir = tempfile::tempdir().unwrap();
    store_with_jobs(dir.path(), 60).await;
    let path = dir.path().join(DB_FILE);
    let len = std::fs::metadata(&path).unwrap().len();
    assert!(len >= 16 * 4096, "the test needs a multi-page database, got {len} bytes");
    // Overwrite the page in the middle of the file (a page of the jobs table's b-tree).
    let page = (len / 4096) / 2;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let garbage: Vec<u8> = (0..4096).map(|_| rng.random()).collect();
    let mut f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    f.seek(SeekFrom::Start(page * 4096)).unwrap();
    f.write_all(&garbage).unwrap();
    f.sync_all().unwrap();
    drop(f);
    // Refused as damaged: by the integrity check, or by SQLite itself when the damaged page is one
    // the start-up reads.
    expect_refused(SqliteStore::open_dir(dir.path()).await, "damaged");
    // `off` skips the check (for a forensic look); the damage then surfaces as a damaged store
    // on the first read that touches it, never as "unavailable".
    let opts = OpenOptions { check: StoreCheck::Off, ..OpenOptions::default() };
    let store = SqliteStore::open_dir_with(dir.path(), &opts).await.expect("opens unchecked");
    let mut damaged = 0;
    for i in 0..60 {
        match store.get_job(&format!("job-{i:03}")).await {
            Ok(_) => {}
            Err(StoreError::Corrupt(_)) => damaged += 1,
            Err(e) => panic!("damage reported as {e:?}"),
        }
    }
    let listing = store.list_jobs(&sdpgd_server::store::JobFilter { limit: 1000, ..Default::default() }).await;
    assert!(damaged > 0 || matches!(listing, Err(StoreError::Corrupt(_))), "no read saw the damaged page");
}

#[tokio::test]
async fn a_store_from_before_markers_is_adopted() {
    let dir = tempfile::tempdir().unwrap();
    store_with_jobs(dir.path(), 2).await;
    let id = std::fs::read_to_string(dir.path().join(MARKER_FILE)).unwrap();
    std::fs::remove_file(dir.path().join(MARKER_FILE)).unwrap();
    let s = SqliteStore::open_dir(dir.path()).await.expect("adopted");
    assert!(s.get_job("job-001").await.unwrap().is_some());
    assert_eq!(std::fs::read_to_string(dir.path().join(MARKER_FILE)).unwrap(), id, "the database keeps its id");
}

#[tokio::test]
async fn readiness_fails_below_the_free_space_floor_and_damage_is_a_server_fault() {
    let dir = tempfile::tempdir().unwrap();
    let ok = SqliteStore::open_dir_with(dir.path(), &OpenOptions { min_free_bytes: 1 << 20, ..OpenOptions::default() }).await.unwrap();
    ok.ping().await.expect("ready with space to spare");
    ok.close().await.unwrap();
    let full = SqliteStore::open_dir_with(dir.path(), &OpenOptions { min_free_bytes: u64::MAX, ..OpenOptions::default() }).await.unwrap();
    match full.ping().await {
        Err(StoreError::Unavailable(m)) => assert!(m.contains("min_free_bytes"), "{m}"),
        other => panic!("readiness must fail below the floor: {other:?}"),
    }
    let e = ApiError::from(StoreError::Corrupt("page 7".into()));
    assert_eq!((e.http_status().as_u16(), e.grpc_code(), e.code()), (500, tonic::Code::DataLoss, "store_damaged"));
    assert_eq!(ApiError::from(StoreError::Unavailable("busy".into())).http_status().as_u16(), 503);
}
