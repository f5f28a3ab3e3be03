//! Service configuration: defaults, then a file (`--config`, TOML or JSON), then environment
//! variables and flags (clap reads both; a flag wins over its variable).
//!
//! | setting | variable | default |
//! |---|---|---|
//! | `http_addr` | `SDPGD_HTTP_ADDR` | `127.0.0.1:8080` |
//! | `grpc_addr` | `SDPGD_GRPC_ADDR` | `127.0.0.1:50051` |
//! | `data_dir` | `SDPGD_DATA_DIR` | `./sdpgd-data` (embedded SQLite store `sdpgd.db`) |
//! | `database_url` | `SDPGD_DATABASE_URL` | unset; `postgres://…` (or `postgresql://…`) selects the shared PostgreSQL store for several replicas, `sqlite:…` an explicit SQLite file |
//! | `workers` | `SDPGD_WORKERS` | number of cores |
//! | `max_queued` | `SDPGD_MAX_QUEUED` | 1000 queued jobs |
//! | `max_body_bytes` | `SDPGD_MAX_BODY_BYTES` | 64 MiB |
//! | `max_run_samples` | `SDPGD_MAX_RUN_SAMPLES` | 5 000 000 entries per run |
//! | `job_time_limit_s` | `SDPGD_JOB_TIME_LIMIT_S` | 3600 s per attempt |
//! | `max_attempts` | `SDPGD_MAX_ATTEMPTS` | 3 |
//! | `retention_s` | `SDPGD_RETENTION_S` | 7 days (finished jobs then purged) |
//! | `auth_token` | `SDPGD_AUTH_TOKEN` | unset (no authentication) |
//! | `lease_s` | `SDPGD_LEASE_S` | 30 s (worker lease, heartbeat every third) |
//! | `shutdown_grace_s` | `SDPGD_SHUTDOWN_GRACE_S` | 30 s (then running jobs are re-queued) |
//! | `retry_after_s` | `SDPGD_RETRY_AFTER_S` | 5 s (`Retry-After` when the queue is full) |
//! | `store_check` | `SDPGD_STORE_CHECK` | `quick` (SQLite `quick_check` at start-up; `full`: `integrity_check`; `off`) |
//! | `min_free_bytes` | `SDPGD_MIN_FREE_BYTES` | 64 MiB (embedded store: readiness fails below this much free disk) |

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// The service configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// REST listen address.
    pub http_addr: SocketAddr,
    /// gRPC listen address.
    pub grpc_addr: SocketAddr,
    /// Where the embedded store lives.
    pub data_dir: PathBuf,
    /// A database URL overriding the embedded store: `postgres://…` (shared by several
    /// replicas) or `sqlite:…`.
    pub database_url: Option<String>,
    /// Concurrent jobs (worker tasks; each solve runs on the blocking pool).
    pub workers: usize,
    /// Most queued (accepted, not started) jobs; submit beyond gets 429 / RESOURCE_EXHAUSTED.
    pub max_queued: usize,
    /// Largest request body (REST) or message (gRPC), bytes.
    pub max_body_bytes: usize,
    /// Largest run, in sample entries over all streams.
    pub max_run_samples: u64,
    /// Wall-time limit of one attempt of a job, seconds.
    pub job_time_limit_s: f64,
    /// Attempts before an interrupted job is marked failed.
    pub max_attempts: u32,
    /// How long finished jobs are kept, seconds.
    pub retention_s: u64,
    /// Optional bearer token required on every request except health, readiness and metrics.
    pub auth_token: Option<String>,
    /// Worker lease, seconds (heartbeat every third of it).
    pub lease_s: f64,
    /// Grace period for running jobs at shutdown, seconds.
    pub shutdown_grace_s: f64,
    /// `Retry-After` seconds when the queue is full.
    pub retry_after_s: u64,
    /// The embedded store's integrity check at start-up.
    pub store_check: StoreCheck,
    /// Readiness of the embedded store fails below this much free space in `data_dir` (0: off).
    pub min_free_bytes: u64,
}

/// How thoroughly the embedded SQLite store is checked when the server starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum StoreCheck {
    /// No check.
    Off,
    /// `PRAGMA quick_check`: every page and b-tree, not the indexes' agreement with the tables
    /// (seconds per GB).
    Quick,
    /// `PRAGMA integrity_check`: also the indexes.
    Full,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            http_addr: "127.0.0.1:8080".parse().expect("literal address"),
            grpc_addr: "127.0.0.1:50051".parse().expect("literal address"),
            data_dir: PathBuf::from("./sdpgd-data"),
            database_url: None,
            workers: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2),
            max_queued: 1000,
            max_body_bytes: 64 << 20,
            max_run_samples: 5_000_000,
            job_time_limit_s: 3600.0,
            max_attempts: 3,
            retention_s: 7 * 24 * 3600,
            auth_token: None,
            lease_s: 30.0,
            shutdown_grace_s: 30.0,
            retry_after_s: 5,
            store_check: StoreCheck::Quick,
            min_free_bytes: 64 << 20,
        }
    }
}

/// Which store a configuration selects.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum StoreChoice {
    /// `data_dir/sdpgd.db`.
    EmbeddedSqlite(PathBuf),
    /// An explicit `sqlite:` URL.
    SqliteUrl(String),
    /// A `postgres://` or `postgresql://` URL: the store shared by several replicas.
    Postgres(String),
}

impl Config {
    /// The defaults with the embedded SQLite store in `data_dir`.
    pub fn embedded(data_dir: PathBuf) -> Config {
        Config { data_dir, ..Config::default() }
    }

    /// Read a TOML (`.toml`) or JSON file over the defaults.
    pub fn from_file(path: &Path) -> anyhow::Result<Config> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("config file {}: {e}", path.display()))?;
        let cfg: Config = if path.extension().is_some_and(|e| e == "json") {
            serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("config file {}: {e}", path.display()))?
        } else {
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("config file {}: {e}", path.display()))?
        };
        Ok(cfg)
    }

    /// Check the values; the error names the setting.
    pub fn validate(&self) -> anyhow::Result<()> {
        let bad = |name: &str, why: &str| Err(anyhow::anyhow!("setting `{name}`: {why}"));
        if self.workers == 0 {
            return bad("workers", "must be at least 1");
        }
        if self.max_queued == 0 {
            return bad("max_queued", "must be at least 1");
        }
        if self.max_body_bytes < 1024 {
            return bad("max_body_bytes", "must be at least 1024");
        }
        if !(self.job_time_limit_s.is_finite() && self.job_time_limit_s > 0.0) {
            return bad("job_time_limit_s", "must be a positive number of seconds");
        }
        if self.max_attempts == 0 {
            return bad("max_attempts", "must be at least 1");
        }
        if !(self.lease_s.is_finite() && self.lease_s >= 0.3) {
            return bad("lease_s", "must be at least 0.3 s");
        }
        if !(self.shutdown_grace_s.is_finite() && self.shutdown_grace_s >= 0.0) {
            return bad("shutdown_grace_s", "must be a non-negative number of seconds");
        }
        if self.auth_token.as_deref().is_some_and(|t| t.trim().is_empty()) {
            return bad("auth_token", "must not be empty when set");
        }
        self.store_choice()?;
        Ok(())
    }

    /// The store this configuration selects.
    pub fn store_choice(&self) -> anyhow::Result<StoreChoice> {
        match self.database_url.as_deref() {
            None => Ok(StoreChoice::EmbeddedSqlite(self.data_dir.clone())),
            Some(u) if u.starts_with("sqlite:") => Ok(StoreChoice::SqliteUrl(u.to_string())),
            Some(u) if u.starts_with("postgres://") || u.starts_with("postgresql://") => Ok(StoreChoice::Postgres(u.to_string())),
            Some(u) => {
                // Name the scheme only: the rest of a URL may hold a password.
                let scheme = u.split_once(':').map(|(s, _)| s).unwrap_or(u);
                Err(anyhow::anyhow!(
                    "setting `database_url`: unsupported URL scheme `{scheme}` (use `postgres://…`, `postgresql://…` or `sqlite:…`)"
                ))
            }
        }
    }
}

/// Command-line and environment overrides of [`Config`] (every one optional).
#[derive(Clone, Debug, Default, clap::Args)]
pub struct ConfigArgs {
    /// Configuration file (TOML, or JSON by extension `.json`).
    #[arg(long, env = "SDPGD_CONFIG")]
    pub config: Option<PathBuf>,
    /// REST listen address [default 127.0.0.1:8080].
    #[arg(long, env = "SDPGD_HTTP_ADDR")]
    pub http_addr: Option<SocketAddr>,
    /// gRPC listen address [default 127.0.0.1:50051].
    #[arg(long, env = "SDPGD_GRPC_ADDR")]
    pub grpc_addr: Option<SocketAddr>,
    /// Data directory of the embedded store [default ./sdpgd-data].
    #[arg(long, env = "SDPGD_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// Database URL overriding the embedded store (`postgres://…` shared by replicas, or `sqlite:…`).
    #[arg(long, env = "SDPGD_DATABASE_URL")]
    pub database_url: Option<String>,
    /// Concurrent jobs [default: number of cores].
    #[arg(long, env = "SDPGD_WORKERS")]
    pub workers: Option<usize>,
    /// Most queued jobs [default 1000].
    #[arg(long, env = "SDPGD_MAX_QUEUED")]
    pub max_queued: Option<usize>,
    /// Largest request body, bytes [default 64 MiB].
    #[arg(long, env = "SDPGD_MAX_BODY_BYTES")]
    pub max_body_bytes: Option<usize>,
    /// Largest run, sample entries [default 5 000 000].
    #[arg(long, env = "SDPGD_MAX_RUN_SAMPLES")]
    pub max_run_samples: Option<u64>,
    /// Wall-time limit per job attempt, seconds [default 3600].
    #[arg(long, env = "SDPGD_JOB_TIME_LIMIT_S")]
    pub job_time_limit_s: Option<f64>,
    /// Attempts before an interrupted job fails [default 3].
    #[arg(long, env = "SDPGD_MAX_ATTEMPTS")]
    pub max_attempts: Option<u32>,
    /// Retention of finished jobs, seconds [default 604800].
    #[arg(long, env = "SDPGD_RETENTION_S")]
    pub retention_s: Option<u64>,
    /// Bearer token required on requests [default: none].
    #[arg(long, env = "SDPGD_AUTH_TOKEN")]
    pub auth_token: Option<String>,
    /// Worker lease, seconds [default 30].
    #[arg(long, env = "SDPGD_LEASE_S")]
    pub lease_s: Option<f64>,
    /// Shutdown grace period, seconds [default 30].
    #[arg(long, env = "SDPGD_SHUTDOWN_GRACE_S")]
    pub shutdown_grace_s: Option<f64>,
    /// `Retry-After` seconds when the queue is full [default 5].
    #[arg(long, env = "SDPGD_RETRY_AFTER_S")]
    pub retry_after_s: Option<u64>,
    /// Integrity check of the embedded store at start-up [default quick].
    #[arg(long, env = "SDPGD_STORE_CHECK", value_enum)]
    pub store_check: Option<StoreCheck>,
    /// Readiness fails below this much free space in the data directory, bytes [default 64 MiB; 0 = off].
    #[arg(long, env = "SDPGD_MIN_FREE_BYTES")]
    pub min_free_bytes: Option<u64>,
}

impl ConfigArgs {
    /// Defaults, then the file, then these overrides; validated.
    pub fn resolve(&self) -> anyhow::Result<Config> {
        let mut c = match &self.config {
            Some(p) => Config::from_file(p)?,
            None => Config::default(),
        };
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = &self.$f { c.$f = v.clone(); } )* };
        }
        set!(http_addr, grpc_addr, data_dir, workers, max_queued, max_body_bytes, max_run_samples, job_time_limit_s, max_attempts, retention_s, lease_s, shutdown_grace_s, retry_after_s, store_check, min_free_bytes);
        if let Some(u) = &self.database_url {
            c.database_url = Some(u.clone());
        }
        if let Some(t) = &self.auth_token {
            c.auth_token = Some(t.clone());
        }
        c.validate()?;
        Ok(c)
    }
}
