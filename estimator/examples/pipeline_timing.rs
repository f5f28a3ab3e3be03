//! Per-stage timings of the thesis-size problem (see benches/pipeline.rs), one row per line:
//! `cargo run --release -p sdpgd-estimator --example pipeline_timing [-- lbfgs]`.
use estimator::{Control, SolveSettings, WarmStart};
fn main() {
    let p = estimator::scenario::thesis_like_problem(7, 60);
    let method = match std::env::args().nth(1).as_deref() { Some("lbfgs") => estimator::GdMethod::Lbfgs, _ => estimator::GdMethod::Auto };
    for w in [WarmStart::SdpBatched { batch_size: 10 }, WarmStart::PriorMean, WarmStart::Smoother] {
        let s = SolveSettings { warm_start: w.clone(), gd: estimator::GdSettings { method, ..Default::default() }, ..Default::default() };
        let _ = estimator::solve(&p, &s, &Control::none(), &|_| {}).unwrap();
        let t = std::time::Instant::now();
        let sol = estimator::solve(&p, &s, &Control::none(), &|_| {}).unwrap();
        println!("{w:?}: total {:.1} ms, J {:.6}", t.elapsed().as_secs_f64() * 1e3, sol.cost);
        for e in &sol.parts {
            println!("  row {:?}: warm {:.1} ms, gd {:.1} ms ({} it, {:?}), posterior {:.1} ms, J_warm {:.3} J {:.6}",
                e.rows, e.timings.warm_start_s * 1e3, e.timings.gd_s * 1e3, e.iterations, e.stop_reason, e.timings.posterior_s * 1e3, e.cost_warm_start, e.cost);
        }
    }
}
