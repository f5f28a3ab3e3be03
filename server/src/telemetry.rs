//! Prometheus metrics (metrics 0.24 + metrics-exporter-prometheus 0.18) and tracing set-up.
//!
//! Metrics: `sdpgd_queue_depth`, `sdpgd_jobs{status}`, `sdpgd_jobs_submitted_total{process}`,
//! `sdpgd_jobs_rejected_total{reason}`, `sdpgd_jobs_finished_total{method,status}`,
//! `sdpgd_solve_duration_seconds{method,size,status}`, `sdpgd_http_requests_total{method,path,status}`,
//! `sdpgd_http_request_duration_seconds{method,path}`, `sdpgd_grpc_requests_total{rpc,code}`.

use std::sync::OnceLock;

use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};

use crate::ops::Ctx;

static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();

/// Install the global recorder once per process (later servers in the same process share it).
pub fn init_metrics() -> Option<&'static PrometheusHandle> {
    HANDLE
        .get_or_init(|| {
            let recorder = PrometheusBuilder::new().build_recorder();
            let handle = recorder.handle();
            metrics::set_global_recorder(recorder).ok().map(|_| handle)
        })
        .as_ref()
}

/// The metrics in Prometheus text format.
pub fn render() -> String {
    init_metrics().map(|h| h.render()).unwrap_or_default()
}

/// Set the queue-depth and jobs-by-status gauges from the store.
pub async fn refresh_gauges(ctx: &Ctx) {
    if let Ok(counts) = ctx.store.counts().await {
        for (status, n) in counts {
            metrics::gauge!("sdpgd_jobs", "status" => status.as_str()).set(n as f64);
            if status == crate::model::JobStatus::Accepted {
                metrics::gauge!("sdpgd_queue_depth").set(n as f64);
            }
        }
    }
}

/// Logs to stderr, filtered by `RUST_LOG` (default `info`); safe to call more than once.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
}
