//! Live fan-out of job events: one `tokio::sync::broadcast` channel per job. Events are
//! persisted by the store first (so late watchers and other replicas replay them) and then
//! published here; watchers merge the two without gaps or duplicates (see `ops::watch_job`).
//! With a store shared by several replicas (PostgreSQL), the store's event relay also publishes
//! here the events other replicas write for jobs watched in this process
//! (`JobStore::relay_events`; it asks [`EventHub::has_watchers`] and [`EventHub::watched_jobs`]).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use tokio::sync::broadcast;

use crate::model::JobEvent;

/// Capacity of each job's channel; a watcher that falls further behind re-reads the store.
const CAPACITY: usize = 1024;

/// The per-job broadcast channels. Cloning gives another handle on the same channels.
#[derive(Default, Clone)]
pub struct EventHub {
    channels: Arc<Mutex<HashMap<String, broadcast::Sender<JobEvent>>>>,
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

    /// Drop the job's channel if nobody watches it any more (a channel left behind by watchers
    /// that went away before the job ended); true when there is no channel now.
    pub fn drop_if_unwatched(&self, job_id: &str) -> bool {
        let mut ch = self.channels.lock().unwrap_or_else(|e| e.into_inner());
        if ch.get(job_id).is_some_and(|tx| tx.receiver_count() > 0) {
            return false;
        }
        ch.remove(job_id);
        true
    }

    /// Whether the job has live watchers in this process.
    pub fn has_watchers(&self, job_id: &str) -> bool {
        let ch = self.channels.lock().unwrap_or_else(|e| e.into_inner());
        ch.get(job_id).is_some_and(|tx| tx.receiver_count() > 0)
    }

    /// The jobs with live watchers in this process.
    pub fn watched_jobs(&self) -> Vec<String> {
        let ch = self.channels.lock().unwrap_or_else(|e| e.into_inner());
        ch.iter().filter(|(_, tx)| tx.receiver_count() > 0).map(|(id, _)| id.clone()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::EventHub;

    #[test]
    fn watchers_are_counted_and_idle_channels_dropped() {
        let hub = EventHub::default();
        let other = hub.clone();
        let rx = hub.subscribe("j");
        assert!(other.has_watchers("j"), "clones share the channels");
        assert_eq!(other.watched_jobs(), vec!["j".to_string()]);
        assert!(!other.drop_if_unwatched("j"));
        drop(rx);
        assert!(!hub.has_watchers("j"));
        assert!(hub.watched_jobs().is_empty());
        assert!(hub.drop_if_unwatched("j"));
        assert!(hub.drop_if_unwatched("never"));
    }
}
