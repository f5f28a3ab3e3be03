//! Peak-memory probe of the GD stage and of the whole pipeline on long horizons: builds the
//! depth-like independent-model problem (`estimator::testing::depth_like_problem`, n_x 6, n_y 1)
//! at the given n_T, then runs one stage and prints wall time and peak RSS.
//!
//! ```text
//! cargo run --release -p sdpgd-estimator --example gd_memory -- <n_T> [gd|smoother|pipeline]
//! ```
//!
//! - `gd`: the dual Kalman smoother's warm start (not measured), then GD (Newton on the
//!   block-tridiagonal Hessian) — the `gd_from_smoother` bench;
//! - `smoother`: the dual Kalman smoother alone;
//! - `pipeline`: `estimator::solve` with the smoother warm start and the Laplace posterior.
//!
//! Peak RSS is VmHWM from /proc/self/status; the stage's own memory is the peak minus the
//! resident set just before it (problem and warm start built). One size per process.

use std::time::Instant;

use estimator::gd::minimize;
use estimator::testing::depth_like_problem;
use estimator::{Control, GdSettings, SolveSettings, WarmStart};

fn status_kb(key: &str) -> u64 {
    let s = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    s.lines()
        .find(|l| l.starts_with(key))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n_t: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100_000);
    let stage = args.get(2).map(String::as_str).unwrap_or("gd");
    let p = depth_like_problem(1, n_t);
    let ctl = Control::none();
    let (rss_before, wall, what) = match stage {
        "gd" => {
            let z0 = estimator::smoother::dual_kalman_smoother(&p, &ctl).expect("smoother");
            let before = status_kb("VmRSS:");
            let t0 = Instant::now();
            let out = minimize(&p, z0, &GdSettings::default(), &ctl).expect("gd");
            (before, t0.elapsed().as_secs_f64(), format!("{} iterations={} stop={:?}", out.method, out.iterations, out.stop_reason))
        }
        "smoother" => {
            let before = status_kb("VmRSS:");
            let t0 = Instant::now();
            let z = estimator::smoother::dual_kalman_smoother(&p, &ctl).expect("smoother");
            (before, t0.elapsed().as_secs_f64(), format!("values={}", z.len()))
        }
        "pipeline" => {
            let settings = SolveSettings { warm_start: WarmStart::Smoother, ..SolveSettings::default() };
            let before = status_kb("VmRSS:");
            let t0 = Instant::now();
            let sol = estimator::solve(&p, &settings, &ctl, &|_| {}).expect("solve");
            (before, t0.elapsed().as_secs_f64(), format!("cost={:.6e} posterior={}", sol.cost, sol.predicted_std.is_some()))
        }
        other => {
            eprintln!("unknown stage `{other}`: expected gd, smoother or pipeline");
            std::process::exit(2);
        }
    };
    let hwm = status_kb("VmHWM:");
    println!(
        "n_T={n_t} stage={stage} {what} wall_s={wall:.4} peak_rss_mb={:.1} stage_delta_mb={:.1} problem_rss_mb={:.1}",
        hwm as f64 / 1024.0,
        hwm.saturating_sub(rss_before) as f64 / 1024.0,
        rss_before as f64 / 1024.0
    );
}
