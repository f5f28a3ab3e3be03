//! Readiness: one store probe shared by `/readyz` and gRPC health.
//!
//! A probe is a committed write ([`JobStore::ping`]: on SQLite a probe row plus a free-space
//! check, on PostgreSQL a probe row in a read-write transaction), so it must not run once per
//! request: a load balancer polling `/readyz` every 100 ms, Kubernetes' probes and the gRPC
//! health loop would otherwise each commit their own. [`Readiness::check`] answers from the last
//! probe while it is younger than [`Readiness::max_age`] and runs at most one probe at a time
//! (callers that arrive during a probe wait for its outcome instead of starting another).

use std::time::{Duration, Instant};

use tokio::sync::Mutex;

use crate::store::{JobStore, StoreError};

/// How long a probe's outcome stands for every caller.
pub const PROBE_MAX_AGE: Duration = Duration::from_secs(1);

/// The last probe's outcome and when it was taken.
#[derive(Debug)]
pub struct Readiness {
    last: Mutex<Option<(Instant, Result<(), StoreError>)>>,
    max_age: Duration,
}

impl Default for Readiness {
    fn default() -> Self {
        Self::with_max_age(PROBE_MAX_AGE)
    }
}

impl Readiness {
    /// Outcomes stand for `max_age` (zero: every check probes).
    pub fn with_max_age(max_age: Duration) -> Self {
        Self { last: Mutex::new(None), max_age }
    }

    /// Whether the store takes writes now (to within `max_age`).
    pub async fn check(&self, store: &dyn JobStore) -> Result<(), StoreError> {
        let mut last = self.last.lock().await;
        if let Some((at, outcome)) = last.as_ref() {
            if at.elapsed() < self.max_age {
                return outcome.clone();
            }
        }
        let outcome = store.ping().await;
        *last = Some((Instant::now(), outcome.clone()));
        outcome
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::sqlite::SqliteStore;
    use sqlx::Connection;

    /// The probe row's value is the time of the last probe write.
    async fn last_probe(dir: &std::path::Path) -> String {
        let url = format!("sqlite://{}", dir.join("sdpgd.db").display());
        let mut c = sqlx::sqlite::SqliteConnection::connect(&url).await.unwrap();
        let v: String = sqlx::query_scalar("SELECT value FROM store_meta WHERE key = 'ready_probe'").fetch_one(&mut c).await.unwrap();
        let _ = c.close().await;
        v
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn checks_within_the_max_age_share_one_probe_write() {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open_dir(dir.path()).await.unwrap();
        let readiness = Readiness::with_max_age(Duration::from_millis(400));
        readiness.check(&store).await.unwrap();
        let first = last_probe(dir.path()).await;
        // Many concurrent checks inside the max age: no new write.
        tokio::time::sleep(Duration::from_millis(5)).await;
        let checks = futures::future::join_all((0..50).map(|_| readiness.check(&store))).await;
        assert!(checks.iter().all(Result::is_ok));
        assert_eq!(last_probe(dir.path()).await, first, "answered from the first probe");
        // Past the max age the next check probes again.
        tokio::time::sleep(Duration::from_millis(450)).await;
        readiness.check(&store).await.unwrap();
        assert_ne!(last_probe(dir.path()).await, first, "a new probe write");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_zero_max_age_probes_every_time() {
        let dir = tempfile::tempdir().unwrap();
        let store = SqliteStore::open_dir(dir.path()).await.unwrap();
        let readiness = Readiness::with_max_age(Duration::ZERO);
        readiness.check(&store).await.unwrap();
        let first = last_probe(dir.path()).await;
        tokio::time::sleep(Duration::from_millis(3)).await;
        readiness.check(&store).await.unwrap();
        assert_ne!(last_probe(dir.path()).await, first);
    }
}
