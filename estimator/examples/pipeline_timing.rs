//! Per-stage timings and final J per warm start, one output row (part) per line:
//!
//! `cargo run --release --workspace --example pipeline_timing [-- <n_T> [lbfgs] [synthetic] [reps=<r>] [fresh] [tol=<t>] [sdp-only]]`
//!
//! - default: the thesis-like problem (`estimator::scenario::thesis_like_problem`: 6 states, rows
//!   x, y, depth solved separately and in parallel) with n_T = 100 samples (the thesis-size job);
//!   24 000 is about an hour at the beam rate;
//! - `synthetic`: the SDP-GD authors' synthetic example (`estimator::testing::synthetic_example`,
//!   propagated covariance, 2 outputs) solved jointly, e.g. `-- 60 synthetic` (`synthetic_nT60`);
//! - `reps=<r>`: the median of r timed solves (after one untimed), default 5 (1 above n_T = 5 000);
//! - `fresh`: a new Clarabel setup per SDP batch (`SdpSettings::reuse_solver = false`, the state
//!   before the shared solver); `tol=<t>`: Clarabel's gap and feasibility tolerances (1e-8).
//!
//! Each line gives the whole solve's wall time and J, then per part the warm-start stage and the
//! GD stage (seconds summed over the starts of a multi-start) and their ratio.
use estimator::settings::SdpForm;
use estimator::{Control, RowMode, SdpSettings, SolveSettings, WarmStart};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let n_t: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(100);
    let method = if args.iter().any(|a| a == "lbfgs") { estimator::GdMethod::Lbfgs } else { estimator::GdMethod::Auto };
    let synthetic = args.iter().any(|a| a == "synthetic");
    let reuse_solver = !args.iter().any(|a| a == "fresh");
    let tol: f64 = args.iter().find_map(|a| a.strip_prefix("tol=").and_then(|r| r.parse().ok())).unwrap_or(1e-8);
    let reps: usize = args
        .iter()
        .find_map(|a| a.strip_prefix("reps=").and_then(|r| r.parse().ok()))
        .unwrap_or(if n_t > 5_000 { 1 } else { 5 });
    let (p, rows) = if synthetic {
        (estimator::testing::synthetic_example(1, n_t).0, RowMode::Joint)
    } else {
        (estimator::scenario::thesis_like_problem(7, n_t), RowMode::Separate)
    };
    println!(
        "{} n_T = {n_t}, rows {rows:?}, median of {reps} solve(s), reuse_solver {reuse_solver}, tol {tol:e}; OPENBLAS_NUM_THREADS={}",
        if synthetic { "synthetic_example" } else { "thesis_like_problem" },
        std::env::var("OPENBLAS_NUM_THREADS").unwrap_or_default()
    );
    let only_sdp = args.iter().any(|a| a == "sdp-only");
    let mut starts = vec![
        ("sdp_batched(10)", WarmStart::SdpBatched { batch_size: 10 }, SdpForm::Reduced),
        ("sdp_full_horizon", WarmStart::SdpFullHorizon, SdpForm::Reduced),
        ("smoother", WarmStart::Smoother, SdpForm::Reduced),
        ("prior_mean", WarmStart::PriorMean, SdpForm::Reduced),
        ("multi_start(10)", WarmStart::MultiStart { sdp_batch_size: Some(10) }, SdpForm::Reduced),
    ];
    if n_t <= 1000 && !synthetic {
        starts.insert(1, ("sdp_batched(10), split form", WarmStart::SdpBatched { batch_size: 10 }, SdpForm::Split));
    }
    if synthetic && n_t > 30 {
        // the full-horizon PSD SDP of the propagated model is minutes beyond n_T ≈ 30
        starts.retain(|(name, _, _)| *name != "sdp_full_horizon");
        starts.iter_mut().for_each(|s| {
            if let WarmStart::MultiStart { sdp_batch_size: None } = s.1 {
                s.1 = WarmStart::MultiStart { sdp_batch_size: Some(10) };
            }
        });
    }
    if only_sdp {
        starts.retain(|(name, _, _)| name.starts_with("sdp_batched"));
    }
    for (name, w, form) in starts {
        let s = SolveSettings {
            warm_start: w.clone(),
            rows,
            sdp: SdpSettings { form, reuse_solver, tol_gap_abs: tol, tol_gap_rel: tol, tol_feas: tol, ..Default::default() },
            gd: estimator::GdSettings { method, ..Default::default() },
            ..Default::default()
        };
        let _ = estimator::solve(&p, &s, &Control::none(), &|_| {}).unwrap();
        let mut runs: Vec<(f64, estimator::Solution)> = (0..reps)
            .map(|_| {
                let t = std::time::Instant::now();
                let sol = estimator::solve(&p, &s, &Control::none(), &|_| {}).unwrap();
                (t.elapsed().as_secs_f64(), sol)
            })
            .collect();
        runs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (wall, sol) = &runs[runs.len() / 2];
        let (warm, gd): (f64, f64) = sol.parts.iter().fold((0.0, 0.0), |(a, b), e| (a + e.timings.warm_start_s, b + e.timings.gd_s));
        println!(
            "{name}: wall {:.2} ms, J {:.9}; summed over parts: warm start {:.2} ms, GD {:.2} ms (warm/GD {:.1}), posterior {:.2} ms",
            wall * 1e3,
            sol.cost,
            warm * 1e3,
            gd * 1e3,
            warm / gd.max(1e-12),
            sol.timings.posterior_s * 1e3
        );
        for e in &sol.parts {
            println!(
                "  part {:?}: warm {:.2} ms, gd {:.2} ms ({} it, {:?}), posterior {:.2} ms, J_warm {:.6} J {:.9}, kept {}{}",
                e.rows,
                e.timings.warm_start_s * 1e3,
                e.timings.gd_s * 1e3,
                e.iterations,
                e.stop_reason,
                e.timings.posterior_s * 1e3,
                e.cost_warm_start,
                e.cost,
                e.warm_start,
                e.sdp.as_ref().map_or(String::new(), |r| format!(", SDP {} batches, {} IPM it, {}", r.batches, r.iterations, r.status))
            );
            if e.starts.len() > 1 {
                for c in &e.starts {
                    println!("      {}: warm {:.2} ms, gd {:.2} ms, J {:.9}", c.warm_start, c.warm_start_s * 1e3, c.gd_s * 1e3, c.cost);
                }
            }
        }
    }
}
