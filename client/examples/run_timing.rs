//! The service's default job on a simulated run, stage by stage and row by row, without the
//! service around it: simulate, build the problem (`ProblemSpec::default()`: rows x, y, depth,
//! the samples as recorded, the evidence's noise choice), solve with `SolveSettings::default()`
//! (batched SDP warm start, GD, posterior). Prints, per row, σ_v chosen, the GD iterations and
//! stop reason, and the times; for measuring where a long run's time goes (issue 10).
//!
//! `cargo run --release --workspace --example run_timing -- [<duration_s>] [seed=<s>] [lawnmower] [warm=smoother|prior|sdp] [tol=<t>] [build-only]`
//! (`tol`: Clarabel's gap and feasibility tolerances for the SDP warm start, default the settings';
//! `build-only`: stop after building the problem and print a fingerprint of it.)
use std::hash::{DefaultHasher, Hash, Hasher};
use std::time::Instant;

use estimator::{Control, SolveSettings, WarmStart};
use sdpgd_client::sim::mission::Mission;
use sdpgd_client::sim::{SimConfig, simulate};
use sdpgd_server::runs::problem::{ProblemSpec, build_problem};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let duration: f64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(120.0);
    let seed: u64 = args.iter().find_map(|a| a.strip_prefix("seed=").and_then(|s| s.parse().ok())).unwrap_or(1);
    let mut config = SimConfig { seed, duration, ..SimConfig::default() };
    if args.iter().any(|a| a == "lawnmower") {
        let tracks = ((duration / 110.0).ceil() as usize).max(1);
        config.mission = Mission::lawnmower(tracks, 100.0, 5.0);
    }
    let warm = match args.iter().find_map(|a| a.strip_prefix("warm=")) {
        Some("smoother") => WarmStart::Smoother,
        Some("prior") => WarmStart::PriorMean,
        _ => SolveSettings::default().warm_start,
    };
    let t0 = Instant::now();
    let sim = simulate(&config).expect("simulate");
    let t_sim = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let built = build_problem(&sim.run, &ProblemSpec::default()).expect("build_problem");
    let t_build = t0.elapsed().as_secs_f64();
    println!("run {duration} s (seed {seed}): n_T = {}, simulate {t_sim:.2} s, build {t_build:.2} s", built.problem.n_t());
    for c in built.noise_choice.iter().flatten() {
        println!("  {}: sigma_v {:.3e}{}, step x{:.3e}, initial x{:.3e}", c.row, c.evidence.sigma_v, if c.evidence.sigma_v_at_floor { " (floor)" } else { "" }, c.evidence.step_factor, c.evidence.initial_factor);
    }
    if args.iter().any(|a| a == "build-only") {
        println!("fingerprint {:016x} (hash of the built problem's Debug text: equal = the same problem bit for bit)", fingerprint(&built));
        return;
    }
    let mut settings = SolveSettings { warm_start: warm, ..SolveSettings::default() };
    if let Some(tol) = args.iter().find_map(|a| a.strip_prefix("tol=").and_then(|t| t.parse::<f64>().ok())) {
        (settings.sdp.tol_gap_abs, settings.sdp.tol_gap_rel, settings.sdp.tol_feas) = (tol, tol, tol);
    }
    let t0 = Instant::now();
    let sol = estimator::solve(&built.problem, &settings, &Control::none(), &|_| {}).expect("solve");
    println!("solve {:.2} s, J {:.6}", t0.elapsed().as_secs_f64(), sol.cost);
    for e in &sol.parts {
        println!(
            "  part {:?}: warm {:.3} s, gd {:.3} s ({} it, {:?}, |g| {:.2e}), posterior {:.3} s, J_warm {:.6} J {:.6}",
            e.rows, e.timings.warm_start_s, e.timings.gd_s, e.iterations, e.stop_reason, e.gradient_norm, e.timings.posterior_s, e.cost_warm_start, e.cost
        );
    }
}

/// A hash of everything built (`{:?}` prints every f64 in its shortest round-trip form).
fn fingerprint(built: &sdpgd_server::runs::problem::BuiltProblem) -> u64 {
    let mut h = DefaultHasher::new();
    format!("{built:?}").hash(&mut h);
    h.finish()
}
