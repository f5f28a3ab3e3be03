//! Peak-memory probe of the SDP stage: solves one SDP (or one batched SDP stage) of the given size
//! on the depth-like problem and prints wall time, status and peak RSS.
//!
//! ```text
//! cargo run --release -p sdpgd-estimator --example sdp_memory -- <n_T> [full|<batch size>] [serial|parallel] [independent|propagated]
//! ```
//!
//! Peak RSS is VmHWM from /proc/self/status; the SDP's own memory is reported as the peak minus
//! the resident set just before the solve (problem built, Clarabel not yet called), next to the
//! estimate of [`estimator::sdp::estimate_memory_bytes`] that guards every solve. The memory
//! model's coefficients were fitted to these deltas. One size per process, so peaks don't mix.
#![allow(non_snake_case)]

use std::time::Instant;

use estimator::problem::Problem;
use estimator::scenario::{SurveyCovariance, survey_line_problem};
use estimator::{Control, SdpSettings};

/// The depth row of the survey line (`estimator::scenario::survey_line_problem`), independent or
/// propagated state covariance.
fn depth_problem(seed: u64, n_t: usize, propagated: bool) -> Problem {
    let covariance = if propagated { SurveyCovariance::Propagated } else { SurveyCovariance::Independent };
    survey_line_problem(seed, n_t, 2, covariance)
}

fn status_kb(key: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with(key))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: sdp_memory <n_T> [full|<batch size>] [serial|parallel] [independent|propagated]";
    let n_t: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or_else(|| {
        eprintln!("{usage}");
        std::process::exit(2)
    });
    let batch: Option<usize> = match args.get(1).map(String::as_str) {
        None | Some("full") => None,
        Some(b) => Some(b.parse().unwrap_or_else(|_| {
            eprintln!("{usage}");
            std::process::exit(2)
        })),
    };
    let parallel = args.get(2).map(String::as_str) == Some("parallel");
    let propagated = args.get(3).map(String::as_str) == Some("propagated");

    let problem = depth_problem(1, n_t, propagated);
    let settings = SdpSettings { memory_budget_bytes: u64::MAX, parallel_batches: parallel, ..SdpSettings::default() };
    let est = estimator::sdp::estimate_memory_bytes(&problem, batch, parallel);
    let rss_before = status_kb("VmRSS:");
    let t0 = Instant::now();
    let ctl = Control::none();
    let out = match batch {
        None => estimator::sdp::solve_full_horizon(&problem, &settings, &ctl).map(|s| vec![s]),
        Some(b) => estimator::sdp::solve_batches(&problem, b, &settings, &ctl),
    };
    let wall = t0.elapsed().as_secs_f64();
    let hwm = status_kb("VmHWM:");
    match out {
        Ok(sols) => {
            let status = sols.iter().map(|s| s.status.as_str()).filter(|s| *s != "Solved").next().unwrap_or("Solved");
            let iterations: u32 = sols.iter().map(|s| s.iterations).sum();
            let objective: f64 = sols.iter().map(|s| s.objective).sum();
            let ipm_s: f64 = sols.iter().map(|s| s.solve_time_s).sum();
            let per_sdp_s: f64 = sols.iter().map(|s| s.wall_time_s).sum();
            let delta_mb = hwm.saturating_sub(rss_before) as f64 / 1024.0;
            println!(
                "n_T={n_t} batch={} parallel={parallel} model={} status={status} iterations={iterations} batches={} objective={objective:.6e} \
                 wall_s={wall:.4} sum_sdp_wall_s={per_sdp_s:.4} sum_ipm_s={ipm_s:.4} peak_rss_mb={:.1} sdp_delta_mb={delta_mb:.1} estimate_mb={:.1} (per sdp {:.1} x {})",
                batch.map_or("full".to_string(), |b| b.to_string()),
                if propagated { "propagated" } else { "independent" },
                sols.len(),
                hwm as f64 / 1024.0,
                est.bytes as f64 / 1048576.0,
                est.per_sdp_bytes as f64 / 1048576.0,
                est.concurrent,
            );
        }
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
