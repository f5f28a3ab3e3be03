//! # sdpgd-server
//!
//! The networked product around the estimator: REST (axum) and gRPC (tonic) over one
//! transport-free core ([`ops`]), a durable job queue ([`store`], SQLite by default) and a
//! worker pool ([`worker`]) that runs `estimator::solve` off the async runtime.
//!
//! ## Layout
//!
//! - [`config`]: settings from file, environment and flags (documented defaults there);
//! - [`ops`]: the core operations; [`error`]: the one error type and its HTTP / gRPC mapping;
//! - [`exec`]: execute requests (validation) and job execution (methods, result documents);
//! - [`store`]: the [`store::JobStore`] trait, its SQLite implementation (embedded default) and
//!   its PostgreSQL implementation (several replicas on one database);
//! - [`worker`]: the worker pool; [`events`]: live fan-out of job events;
//! - [`rest`], [`grpc`]: the transports; [`openapi`] completes the OpenAPI document, [`schema`]
//!   holds the schemas of request members decoded by hand; [`telemetry`]: metrics and logs;
//! - [`runs`]: vehicle runs (the recorded streams a user brings), their import from ROS bags, and
//!   the estimation problems built from them.
//!
//! ## Durability
//!
//! A job is committed (with its idempotency key) before the submit reply. Workers claim jobs
//! with a lease and heartbeat; at start-up, jobs left `running` by a dead process are re-queued
//! (the embedded SQLite store belongs to one process) or, past `max_attempts`, failed with the
//! reason. On PostgreSQL, shared by several replicas, only expired leases are re-queued (by any
//! replica's maintenance loop), and events of jobs running elsewhere reach local watchers
//! through LISTEN/NOTIFY (see [`store::postgres`]). A result is stored in the same transaction
//! that marks the job successful, and only by the lease owner, so it is stored exactly once.

pub mod config;
pub mod error;
pub mod events;
pub mod export;
pub mod exec;
pub mod grpc;
pub mod model;
pub mod ogc;
pub mod openapi;
pub mod ops;
pub mod profile;
pub mod readiness;
pub mod rest;
pub mod runs;
pub mod schema;
pub mod store;
pub mod survey;
pub mod telemetry;
pub mod web;
pub mod worker;

use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::watch;

pub use config::Config;

/// Open the store the configuration selects.
pub async fn open_store(config: &Config) -> anyhow::Result<Arc<dyn store::JobStore>> {
    Ok(match config.store_choice()? {
        config::StoreChoice::EmbeddedSqlite(dir) => {
            let options = store::sqlite::OpenOptions { check: config.store_check, min_free_bytes: config.min_free_bytes, dir: None };
            Arc::new(store::sqlite::SqliteStore::open_dir_with(&dir, &options).await?)
        }
        config::StoreChoice::SqliteUrl(url) => Arc::new(store::sqlite::SqliteStore::open_url(&url).await?),
        config::StoreChoice::Postgres(url) => Arc::new(store::postgres::PgStore::open(&url).await?),
    })
}

/// Run the service on the given listeners until `shutdown` completes; then stop accepting,
/// let running jobs finish for up to `shutdown_grace_s`, re-queue the rest, and return.
pub async fn serve(
    config: Config,
    http: TcpListener,
    grpc: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    config.validate()?;
    let store = open_store(&config).await?;
    serve_store(config, store, http, grpc, shutdown).await
}

/// [`serve`] on a store the caller opened (the fault tests wrap one to inject outages).
pub async fn serve_store(
    config: Config,
    store: Arc<dyn store::JobStore>,
    http: TcpListener,
    grpc: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    config.validate()?;
    telemetry::init_metrics();
    recover_interrupted(store.as_ref(), &config).await?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let ctx = Arc::new(ops::Ctx {
        config: config.clone(),
        store,
        hub: events::EventHub::default(),
        queued: Default::default(),
        running: Default::default(),
        leases: Default::default(),
        instance_id: uuid::Uuid::new_v4().simple().to_string()[..12].to_string(),
        shutting_down: Default::default(),
        shutdown: stop_rx.clone(),
        readiness: Default::default(),
    });
    let workers = worker::spawn_workers(ctx.clone(), stop_rx.clone());
    // Live events of jobs running on other replicas (shared stores only).
    let relay = ctx.store.clone().relay_events(ctx.hub.clone(), ctx.queued.clone(), stop_rx.clone());
    let maintenance = spawn_maintenance(ctx.clone(), stop_rx.clone());

    // The listeners stop on their own signal, after the workers were told to stop claiming.
    let (listen_stop_tx, listen_stop_rx) = watch::channel(false);
    let http_task = spawn_http(ctx.clone(), http, listen_stop_rx.clone());
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<SdpgdServer>().await;
    let health_task = spawn_grpc_health(ctx.clone(), health_reporter.clone(), stop_rx.clone());
    let grpc_task = spawn_grpc(ctx.clone(), grpc, health_service, listen_stop_rx)?;

    tracing::info!(workers = config.workers, "sdpgd-server ready");
    shutdown.await;
    tracing::info!("shutting down: no new requests, running jobs get {} s", config.shutdown_grace_s);
    ctx.shutting_down.store(true, Ordering::SeqCst);
    let _ = stop_tx.send(true);
    let _ = listen_stop_tx.send(true);
    health_reporter.set_not_serving::<SdpgdServer>().await;

    drain_workers(&ctx, workers).await;
    maintenance.abort();
    health_task.abort();
    if let Some(r) = relay {
        r.abort();
    }
    let _ = tokio::time::timeout(Duration::from_secs(5), http_task).await;
    let _ = tokio::time::timeout(Duration::from_secs(5), grpc_task).await;
    if let Err(e) = ctx.store.close().await {
        tracing::warn!(error = %e, "could not close the store cleanly");
    }
    Ok(())
}

/// The gRPC service type, as gRPC health names it.
type SdpgdServer = sdpgd_proto::v1::sdpgd_server::SdpgdServer<grpc::GrpcService>;

/// Start-up recovery. A store only this process uses: every job left running was interrupted.
/// A shared store (PostgreSQL): only expired leases; the other replicas' running jobs are theirs.
async fn recover_interrupted(store: &dyn store::JobStore, config: &Config) -> anyhow::Result<()> {
    let recovery = store.recover(config.max_attempts, !store.is_shared()).await?;
    if !recovery.requeued.is_empty() || !recovery.failed.is_empty() {
        tracing::info!(requeued = recovery.requeued.len(), failed = recovery.failed.len(), "recovered interrupted jobs");
    }
    Ok(())
}

/// Maintenance, once a lease period: expired leases (other processes sharing a store) and
/// retention of finished jobs ([`maintain`]).
fn spawn_maintenance(ctx: Arc<ops::Ctx>, mut stop: watch::Receiver<bool>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut after_outage = false;
        loop {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs_f64(ctx.config.lease_s.max(1.0))) => {}
                _ = stop.changed() => return,
            }
            after_outage = !maintain(&ctx, after_outage).await;
        }
    })
}

/// One maintenance round; false when the store failed in it. First the leases held here are
/// renewed ([`worker::renew_held_leases`]): after an outage longer than the lease a job a worker
/// here still solves or finishes has an expired lease, and the recovery must not re-queue it
/// (the finish would then be refused and the solved job run again). Recovery runs only once
/// every renewal succeeded, and not in the first round after a round the store failed in: a
/// holder on another replica, whose heartbeats failed through the same outage, gets a lease
/// period with the store back to renew before its expired lease is taken.
async fn maintain(ctx: &ops::Ctx, after_outage: bool) -> bool {
    if !worker::renew_held_leases(ctx).await {
        return false;
    }
    if !after_outage {
        match ctx.store.recover(ctx.config.max_attempts, false).await {
            Ok(r) if !r.requeued.is_empty() => ctx.queued.notify_waiters(),
            Ok(_) => {}
            Err(e) => {
                tracing::warn!(error = %e, "recovering expired leases failed");
                return false;
            }
        }
    }
    let before = model::now_ms() - (ctx.config.retention_s as i64).saturating_mul(1000);
    match ctx.store.purge_finished(before).await {
        Ok(_) => true,
        Err(e) => {
            tracing::warn!(error = %e, "purging finished jobs past their retention failed");
            false
        }
    }
}

/// The REST listener, until `stop` turns true (requests in flight finish).
fn spawn_http(ctx: Arc<ops::Ctx>, http: TcpListener, mut stop: watch::Receiver<bool>) -> tokio::task::JoinHandle<std::io::Result<()>> {
    let app = rest::router(ctx);
    tokio::spawn(async move {
        axum::serve(http, app)
            .with_graceful_shutdown(async move {
                let _ = stop.wait_for(|v| *v).await;
            })
            .await
    })
}

/// gRPC health follows `/readyz` (the same shared probe, [`readiness`]): NOT_SERVING while the
/// store does not take writes.
fn spawn_grpc_health(
    ctx: Arc<ops::Ctx>,
    reporter: tonic_health::server::HealthReporter,
    mut stop: watch::Receiver<bool>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut serving = true;
        loop {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_secs(2)) => {}
                _ = stop.changed() => return,
            }
            let ok = ctx.readiness.check(ctx.store.as_ref()).await.is_ok();
            if ok != serving {
                serving = ok;
                if ok {
                    tracing::info!("store takes writes again: gRPC health SERVING");
                    reporter.set_serving::<SdpgdServer>().await;
                } else {
                    tracing::warn!("store does not take writes: gRPC health NOT_SERVING");
                    reporter.set_not_serving::<SdpgdServer>().await;
                }
            }
        }
    })
}

/// The gRPC listener: health, reflection (v1 for grpcurl and current tools, v1alpha for
/// grpcio-reflection's client and older tools, from the same descriptors) and the service behind
/// the token check, until `stop` turns true.
fn spawn_grpc<H: tonic_health::pb::health_server::Health>(
    ctx: Arc<ops::Ctx>,
    grpc: TcpListener,
    health: tonic_health::pb::health_server::HealthServer<H>,
    mut stop: watch::Receiver<bool>,
) -> anyhow::Result<tokio::task::JoinHandle<Result<(), tonic::transport::Error>>> {
    let reflection_builder = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(sdpgd_proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection = reflection_builder().build_v1()?;
    let reflection_v1alpha = reflection_builder().build_v1alpha()?;
    let token = ctx.config.auth_token.clone();
    let max_decoding = ctx.config.max_body_bytes.saturating_mul(2).saturating_add(1 << 20);
    let svc = SdpgdServer::new(grpc::GrpcService::new(ctx)).max_decoding_message_size(max_decoding).max_encoding_message_size(usize::MAX);
    let svc = tonic::service::interceptor::InterceptedService::new(svc, grpc::auth_interceptor(token));
    Ok(tokio::spawn(async move {
        tonic::transport::Server::builder()
            .layer(tower::util::MapResponseLayer::new(grpc::over_limit_is_resource_exhausted))
            .add_service(health)
            .add_service(reflection)
            .add_service(reflection_v1alpha)
            .add_service(svc)
            .serve_with_incoming_shutdown(tokio_stream::wrappers::TcpListenerStream::new(grpc), async move {
                let _ = stop.wait_for(|v| *v).await;
            })
            .await
    }))
}

/// Let running jobs finish for the grace period, then cancel them (they are re-queued).
async fn drain_workers(ctx: &ops::Ctx, workers: Vec<tokio::task::JoinHandle<()>>) {
    let grace = Duration::from_secs_f64(ctx.config.shutdown_grace_s);
    let all = futures::future::join_all(workers);
    tokio::pin!(all);
    if tokio::time::timeout(grace, &mut all).await.is_err() {
        for t in ctx.running.lock().unwrap_or_else(|e| e.into_inner()).values() {
            t.cancel();
        }
        let _ = all.await;
    }
}
