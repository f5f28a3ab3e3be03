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

use estimator::problem::{MeasurementNoise, PerStep, Prior, Problem, SdpScaling, StateCovariance};
use estimator::{Control, SdpSettings};
use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The depth-like problem with the thesis settings: n_x 6 (position, velocity), n_y 1 (range to
/// the seabed), Σ_x = 5·I per step (independent model) or Σ_x0 = 5·I, A = [[I, I], [0, I]],
/// Σ_w = 0.1·I (propagated), σ_v = 0.01, random-walk prior with C_0 prior mean [1 … 1],
/// Σ_θ0 = Σ_η = I.
fn depth_problem(seed: u64, n_t: usize, propagated: bool) -> Problem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n_x = 6;
    let nominal_state = Mat::from_fn(n_t, n_x, |k, j| {
        let t = k as f64;
        match j {
            0 => 1.5 * t,
            1 => 0.2 * t,
            2 => 10.0 + 0.5 * (0.05 * t).sin(),
            3 => 1.5,
            4 => 0.2,
            _ => 0.025 * (0.05 * t).cos(),
        }
    });
    let measurements = Mat::from_fn(n_t, 1, |k, _| {
        let seabed = 30.0 + 2.0 * (0.05 * nominal_state[(k, 0)]).sin();
        let e: f64 = StandardNormal.sample(&mut rng);
        seabed - nominal_state[(k, 2)] + 0.01 * e
    });
    let eye = |n: usize, s: f64| Mat::from_fn(n, n, |i, j| if i == j { s } else { 0.0 });
    let state_covariance = if propagated {
        let a = Mat::from_fn(n_x, n_x, |i, j| if i == j || j == i + 3 { 1.0 } else { 0.0 });
        StateCovariance::Propagated {
            transition: PerStep::Constant(a),
            initial: eye(n_x, 5.0),
            process_noise: PerStep::Constant(eye(n_x, 0.1)),
        }
    } else {
        StateCovariance::Independent { blocks: PerStep::Constant(eye(n_x, 5.0)) }
    };
    Problem::new(
        nominal_state,
        measurements,
        MeasurementNoise::Blocks(PerStep::Constant(eye(1, 1e-4))),
        state_covariance,
        Prior::random_walk(n_t, &[1.0; 6], &[0.0; 6], eye(n_x, 1.0), eye(n_x, 1.0)),
        false,
        SdpScaling::default(),
    )
    .expect("valid depth problem")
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
