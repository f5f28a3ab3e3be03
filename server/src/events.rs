//! Live fan-out of job events: one `tokio::sync::broadcast` channel per job. Events are
//! persisted by the store first (so late watchers and other replicas replay them) and then
//! published here; watchers merge the two without gaps or duplicates (see `ops::watch_job`).

use std::collections::HashMap;
use std::sync::Mutex;

use tokio::sync::broadcast;

use crate::model::JobEvent;

/// Capacity of each job's channel; a watcher that falls further behind re-reads the store.
const CAPACITY: usize = 1024;

/// The per-job broadcast channels.
#[derive(Default)]
pub struct EventHub {
    channels: Mutex<HashMap<String, broadcast::Sender<JobEvent>>>,
}

impl EventHub {
    /// Subscribe to a job's live events (creating its channel).
    pub fn subscribe(&self, job_id: &str) -> broadcast::Receiver<JobEvent> {
        let mut ch = self.channels.lock().unwrap_or_else(|e| e.into_inner());
        ch.entry(job_id.to_string()).or_insert_with(|| broadcast::channel(CAPACITY).0).subscribe()
    }

    /// Publish a persisted event to the job's live watchers (if any).
    pub fn publish(&self, job_id: &str, event: JobEvent) {
        let ch = self.channels.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(tx) = ch.get(job_id) {
            let _ = tx.send(event);
        }
    }

    /// Drop a job's channel (after its terminal event, or when it is deleted); its watchers see
    /// the channel close and finish from the store.
    pub fn close(&self, job_id: &str) {
        let mut ch = self.channels.lock().unwrap_or_else(|e| e.into_inner());
        ch.remove(job_id);
    }
}
