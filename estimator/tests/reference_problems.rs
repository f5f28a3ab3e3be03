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
