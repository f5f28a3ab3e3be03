//! The MAP estimate is the problem's, whatever the warm start: the service's default problem
//! (`ProblemSpec::default()`: rows x, y, depth, every sample as recorded, the evidence's noise
//! choice) on a simulated 5-minute run, solved from the batched SDP (the default), the Kalman
//! smoother and the prior mean, ends at the same J on every row.
//!
//! The run is where GD's conditioning is worst: x̄ grows along the track while the evidence puts
//! σ_v of the position rows at its 1 mm floor, so the Hessian's diagonal spans many orders of
//! magnitude. With Newton's damping λI unscaled (before Marquardt's scaling in `gd::newton`) the
//! y row ran into the 2 000-iteration cap from the SDP and the prior mean (14 s in a debug
//! build) and the three starts ended up to 100 nats apart on this run.

use estimator::{Control, SolveSettings, StopReason, WarmStart};
use sdpgd_client::sim::{SimConfig, simulate};
use sdpgd_server::runs::problem::{ProblemSpec, build_problem};

#[test]
fn every_warm_start_reaches_the_same_map_on_a_five_minute_run() {
    let sim = simulate(&SimConfig { seed: 1, duration: 300.0, ..SimConfig::default() }).unwrap();
    let built = build_problem(&sim.run, &ProblemSpec::default()).unwrap();
    assert!(built.problem.n_t() > 1_900, "n_T = {}", built.problem.n_t());
    let mut costs: Vec<(WarmStart, Vec<f64>)> = Vec::new();
    for warm_start in [SolveSettings::default().warm_start, WarmStart::Smoother, WarmStart::PriorMean] {
        let settings = SolveSettings { warm_start: warm_start.clone(), posterior: false, ..SolveSettings::default() };
        let sol = estimator::solve(&built.problem, &settings, &Control::none(), &|_| {}).unwrap();
        for (e, row) in sol.parts.iter().zip(&built.rows) {
            assert!(e.iterations <= 100, "{warm_start:?}, row {row:?}: {} Newton iterations ({:?})", e.iterations, e.stop_reason);
            assert!(
                matches!(e.stop_reason, StopReason::GradientTolerance | StopReason::CostTolerance),
                "{warm_start:?}, row {row:?}: {:?}",
                e.stop_reason
            );
            assert!(e.cost <= e.cost_warm_start);
        }
        costs.push((warm_start, sol.parts.iter().map(|e| e.cost).collect()));
    }
    let (_, reference) = &costs[0];
    for (w, c) in &costs[1..] {
        for (i, (a, b)) in c.iter().zip(reference).enumerate() {
            let rel = (a - b).abs() / b.abs();
            assert!(rel < 1e-9, "row {:?}: {w:?} ends at J {a}, the SDP start at {b} ({:+.3e} nats)", built.rows[i], a - b);
        }
    }
}
