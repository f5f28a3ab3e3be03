//! The shared reference problems (`shared/data/reference-problems/`), solved by an independent
//! port of the MATLAB reference: our final cost must be no worse than theirs (1e-6 relative),
//! from each warm start they ran, and our warm-start costs are compared with theirs.
//!
//! Skipped, with a message, when the shared folder is not beside the checkout.

use std::path::PathBuf;

use estimator::format::parse_problem;
use estimator::{Control, Evaluator, SolveSettings, WarmStart};

fn shared_dir() -> Option<PathBuf> {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    [manifest.join("../../shared/data/reference-problems"), PathBuf::from("/work/shared/data/reference-problems")]
        .into_iter()
        .find(|p| p.join("results.json").is_file())
}

fn load(dir: &PathBuf, name: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap()).unwrap()
}

#[test]
fn final_cost_is_no_worse_than_the_reference_port() {
    let Some(dir) = shared_dir() else {
        eprintln!("SKIPPED: shared/data/reference-problems not found beside the checkout");
        return;
    };
    let results: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap();
    let mut checked = 0;
    for (name, runs) in results.as_object().unwrap() {
        let parsed = parse_problem(&load(&dir, name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let expected_evaluator = if name.starts_with("depth") { Evaluator::Independent } else { Evaluator::Propagated };
        for (warm, reference) in runs.as_object().unwrap() {
            let warm_start = match warm.as_str() {
                "clarabel" => WarmStart::SdpFullHorizon,
                "batch" => WarmStart::SdpBatched { batch_size: 10 },
                "nosdp" => WarmStart::PriorMean,
                other => panic!("unknown warm start {other}"),
            };
            let settings = SolveSettings { warm_start, posterior: false, ..SolveSettings::default() };
            let solution = estimator::solve(&parsed.problem, &settings, &Control::none(), &|_| {})
                .unwrap_or_else(|e| panic!("{name}/{warm}: {e}"));
            // The reference solves all rows jointly in one problem; so do we when n_y > 1 unless
            // rows are separate — the sum of separate-row costs is the joint cost only when the
            // rows decouple, so compare against a joint solve as the reference did.
            let joint = SolveSettings { rows: estimator::RowMode::Joint, ..settings.clone() };
            let joint_solution = estimator::solve(&parsed.problem, &joint, &Control::none(), &|_| {}).unwrap();
            let ours = joint_solution.cost;
            let theirs = reference["cost_final"].as_f64().unwrap();
            let part = &joint_solution.parts[0];
            eprintln!(
                "{name:>22} {warm:>8}: J_final ours {ours:.9} theirs {theirs:.9} | J_warm ours {:.6} theirs {:.6} | {:?}, {} iterations, {:?}, {:.1} ms (rows separately: J = {:.6})",
                part.cost_warm_start,
                reference["cost_at_warm_start"].as_f64().unwrap(),
                part.evaluator,
                part.iterations,
                part.stop_reason,
                joint_solution.timings.total_s * 1e3,
                solution.cost,
            );
            assert_eq!(part.evaluator, expected_evaluator, "{name}: structure not recognised");
            assert!(ours <= theirs + 1e-6 * theirs.abs().max(1.0), "{name}/{warm}: our final J {ours} is worse than the reference port's {theirs}");
            checked += 1;
        }
    }
    assert!(checked >= 15, "expected every reference run to be checked, got {checked}");
}

/// From every warm start we offer — the SDP (full horizon, batched), the prior mean, the dual
/// Kalman smoother and the multi-start — the final J on each reference problem is no worse than
/// the best the reference port reached (1e-6 relative), and the multi-start keeps the lowest J
/// of its candidates and names it.
#[test]
fn every_warm_start_reaches_the_reference_cost() {
    let Some(dir) = shared_dir() else {
        eprintln!("SKIPPED: shared/data/reference-problems not found beside the checkout");
        return;
    };
    let results: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap();
    // (the full-horizon SDP of the propagated synthetic problems takes minutes in the dev
    // profile and is covered by the test above; here it runs on the depth problems only)
    let starts = [
        WarmStart::SdpFullHorizon,
        WarmStart::SdpBatched { batch_size: 10 },
        WarmStart::PriorMean,
        WarmStart::Smoother,
        WarmStart::MultiStart { sdp_batch_size: Some(10) },
    ];
    for (name, runs) in results.as_object().unwrap() {
        let parsed = parse_problem(&load(&dir, name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        let best_theirs = runs
            .as_object()
            .unwrap()
            .values()
            .map(|r| r["cost_final"].as_f64().unwrap())
            .fold(f64::INFINITY, f64::min);
        for warm_start in &starts {
            if *warm_start == WarmStart::SdpFullHorizon && !name.starts_with("depth") {
                continue;
            }
            let settings =
                SolveSettings { warm_start: warm_start.clone(), posterior: false, rows: estimator::RowMode::Joint, ..SolveSettings::default() };
            let sol = estimator::solve(&parsed.problem, &settings, &Control::none(), &|_| {})
                .unwrap_or_else(|e| panic!("{name}/{warm_start:?}: {e}"));
            let part = &sol.parts[0];
            eprintln!("{name:>22} {:>24}: J_final {:.9} (port's best {best_theirs:.9}), {:.1} ms", part.warm_start, sol.cost, sol.timings.total_s * 1e3);
            assert!(
                sol.cost <= best_theirs + 1e-6 * best_theirs.abs().max(1.0),
                "{name}/{warm_start:?}: final J {} is worse than the reference port's best {best_theirs}",
                sol.cost
            );
            if let WarmStart::MultiStart { .. } = warm_start {
                assert_eq!(part.starts.len(), 3, "{name}: SDP, smoother, prior mean");
                let best = part.starts.iter().map(|s| s.cost).fold(f64::INFINITY, f64::min);
                assert_eq!(part.cost, best, "{name}: the multi-start keeps the lowest J");
                let winner = part.starts.iter().find(|s| s.cost == best).unwrap();
                assert_eq!(part.warm_start, winner.warm_start, "{name}: the winner is named");
                assert!(part.starts[0].warm_start.starts_with("sdp_"), "{name}: the SDP is tried first");
            } else {
                assert_eq!(part.starts.len(), 1);
                assert_eq!(part.starts[0].cost, part.cost);
            }
        }
    }
}
