//! `sdpgd-server`: `serve` runs the service; `estimate PROBLEM.json` solves one problem file
//! without a server (SDP-GD, the smoother, the smoothing spline, or the sonar-SLAM baseline on the file's `navigation`
//! block) and prints one JSON object. Exit codes: 0 ok, 2 bad input, 1 other failures.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use sdpgd_server::config::ConfigArgs;

#[derive(Parser)]
#[command(name = "sdpgd-server", version, about = "SDP-GD estimation service")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Method {
    Sdpgd,
    Smoother,
    /// The cubic smoothing spline of each measurement row (λ by maximum likelihood), on the
    /// step index as time (a problem file has no sample times).
    SmoothingSpline,
    SonarSlam,
}

#[derive(Clone, Copy, ValueEnum)]
enum Covariance {
    Independent,
    Propagated,
}

#[derive(Clone, Copy, ValueEnum)]
enum Rows {
    Separate,
    Joint,
}

#[derive(Subcommand)]
enum Command {
    /// Run the REST and gRPC service (configuration: file, SDPGD_* environment, flags).
    Serve(ConfigArgs),
    /// Solve a problem file and print the solution JSON (no server).
    Estimate {
        /// The problem file (structured or reference form).
        problem: PathBuf,
        #[arg(long, value_enum, default_value = "sdpgd")]
        method: Method,
        /// Batched SDP warm start with this batch size (default 10).
        #[arg(long)]
        batch_size: Option<usize>,
        /// Skip the SDP: start GD from the prior mean.
        #[arg(long)]
        no_sdp: bool,
        /// SDP over the full horizon instead of batches.
        #[arg(long)]
        full_horizon: bool,
        /// Covariance model for reference-form problems whose structure allows both.
        #[arg(long, value_enum)]
        covariance: Option<Covariance>,
        #[arg(long, value_enum, default_value = "separate")]
        rows: Rows,
        /// sonar-slam: low-pass the map run's ranges (Butterworth, zero phase) before the lookup
        /// (overrides `navigation.settings.prefilter`).
        #[arg(long)]
        prefilter: bool,
    },
}

fn main() -> ExitCode {
    // Before any thread exists (OpenBLAS threading on few cores slows small solves badly; the
    // estimator also calls openblas_set_num_threads(1) before its first solve).
    if std::env::var_os("OPENBLAS_NUM_THREADS").is_none() {
        // SAFETY: single-threaded at this point.
        unsafe { std::env::set_var("OPENBLAS_NUM_THREADS", "1") };
    }
    let cli = Cli::parse();
    match cli.command {
        Command::Serve(args) => serve(args),
        Command::Estimate { problem, method, batch_size, no_sdp, full_horizon, covariance, rows, prefilter } => {
            estimate(problem, method, batch_size, no_sdp, full_horizon, covariance, rows, prefilter)
        }
    }
}

fn serve(args: ConfigArgs) -> ExitCode {
    sdpgd_server::telemetry::init_tracing();
    let config = match args.resolve() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("sdpgd-server: {e}");
            return ExitCode::from(2);
        }
    };
    let rt = match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("sdpgd-server: cannot start the runtime: {e}");
            return ExitCode::from(1);
        }
    };
    let r: anyhow::Result<()> = rt.block_on(async move {
        let http = tokio::net::TcpListener::bind(config.http_addr).await.map_err(|e| anyhow::anyhow!("binding {}: {e}", config.http_addr))?;
        let grpc = tokio::net::TcpListener::bind(config.grpc_addr).await.map_err(|e| anyhow::anyhow!("binding {}: {e}", config.grpc_addr))?;
        // Machine-readable addresses (tests and scripts start the server on port 0).
        println!("{}", serde_json::json!({"http": http.local_addr()?.to_string(), "grpc": grpc.local_addr()?.to_string()}));
        sdpgd_server::serve(config, http, grpc, shutdown_signal()).await
    });
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sdpgd-server: {e:#}");
            ExitCode::from(1)
        }
    }
}

async fn shutdown_signal() {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    {
        let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(s) => s,
            Err(_) => {
                let _ = ctrl_c.await;
                return;
            }
        };
        tokio::select! {
            _ = ctrl_c => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = ctrl_c.await;
    }
}

fn estimate(
    path: PathBuf,
    method: Method,
    batch_size: Option<usize>,
    no_sdp: bool,
    full_horizon: bool,
    covariance: Option<Covariance>,
    rows: Rows,
    prefilter: bool,
) -> ExitCode {
    use estimator::format::CovarianceModel;
    use estimator::{Control, RowMode, SolveSettings, WarmStart};
    let bad = |msg: String| {
        eprintln!("sdpgd-server estimate: {msg}");
        ExitCode::from(2)
    };
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) => return bad(format!("{}: {e}", path.display())),
    };
    let cov = covariance.map(|c| match c {
        Covariance::Independent => CovarianceModel::Independent,
        Covariance::Propagated => CovarianceModel::Propagated,
    });
    let parsed = match estimator::format::parse_problem_str(&text, cov) {
        Ok(p) => p,
        Err(e) => return bad(format!("{}: {e}", path.display())),
    };
    let mut settings = SolveSettings { rows: if matches!(rows, Rows::Joint) { RowMode::Joint } else { RowMode::Separate }, ..SolveSettings::default() };
    if no_sdp {
        settings.warm_start = WarmStart::PriorMean;
    } else if full_horizon {
        settings.warm_start = WarmStart::SdpFullHorizon;
    } else if let Some(b) = batch_size {
        settings.warm_start = WarmStart::SdpBatched { batch_size: b };
    }
    if let Err(e) = settings.validate() {
        return bad(format!("setting `{}`: {}", e.field, e.reason));
    }
    let ctl = Control::none();
    let out = match method {
        Method::Sdpgd => match estimator::solve(&parsed.problem, &settings, &ctl, &|_| {}) {
            Ok(sol) => {
                let mut j = estimator::format::solution_to_json(&sol, &parsed.problem, &parsed.structure, &parsed.warnings);
                if let serde_json::Value::Object(o) = &mut j {
                    o.insert("method".into(), "sdpgd".into());
                    o.insert("structure".into(), serde_json::to_value(&parsed.structure).unwrap_or_default());
                }
                j
            }
            Err(e) => return fail(e),
        },
        Method::Smoother => match estimator::smoother::dual_kalman_smoother(&parsed.problem, &ctl) {
            Ok(z) => serde_json::json!({"method": "smoother", "structure": parsed.structure, "z": z}),
            Err(e) => return fail(e),
        },
        Method::SmoothingSpline => {
            let times: Vec<f64> = (0..parsed.problem.n_t()).map(|k| k as f64).collect();
            match sdpgd_server::exec::smoothing_spline_json(&parsed.problem, &times, None) {
                Ok(mut j) => {
                    if let serde_json::Value::Object(o) = &mut j {
                        o.insert("method".into(), "smoothing-spline".into());
                    }
                    j
                }
                Err(e) => return bad(format!("{}: {}", path.display(), e.message)),
            }
        }
        Method::SonarSlam => {
            let Some(nav) = &parsed.navigation else {
                return bad(format!(
                    "{}: method sonar-slam needs the problem's `navigation` block (the map run and the test run: docs/problem-format.md)",
                    path.display()
                ));
            };
            let mut settings = nav.settings.clone();
            settings.prefilter |= prefilter;
            match estimator::baselines::sonar_slam::sonar_slam(&nav.map, &nav.test, &settings) {
                Ok(r) => {
                    let mut j = estimator::format::sonar_slam_to_json(&r, &settings);
                    if let serde_json::Value::Object(o) = &mut j {
                        o.insert("method".into(), "sonar-slam".into());
                    }
                    j
                }
                // The file's data were validated when parsed; what is left is a setting checked
                // against the data (e.g. the pre-filter cutoff against the sample rate).
                Err(e @ estimator::baselines::BaselineError::Numerical { .. }) => {
                    eprintln!("sdpgd-server estimate: {}: navigation: {e}", path.display());
                    return ExitCode::from(1);
                }
                Err(e) => return bad(format!("{}: navigation: {e}", path.display())),
            }
        }
    };
    println!("{out}");
    ExitCode::SUCCESS
}

fn fail(e: estimator::EstimatorError) -> ExitCode {
    use estimator::EstimatorError as E;
    eprintln!("sdpgd-server estimate: {e}");
    match e {
        E::Problem(_) | E::Settings(_) | E::SdpTooLarge { .. } => ExitCode::from(2),
        _ => ExitCode::from(1),
    }
}
