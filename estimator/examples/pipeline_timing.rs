//! Per-stage timings and final J of the thesis-like problem (see benches/pipeline.rs) per warm
//! start, one output row per line:
//! `cargo run --release -p sdpgd-estimator --example pipeline_timing [-- <n_T> [lbfgs]]`
//! (n_T = 60 by default: the thesis size; 24 000 is about an hour at the beam rate).
use estimator::settings::SdpForm;
use estimator::{Control, SdpSettings, SolveSettings, WarmStart};
fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let n_t: usize = args.first().and_then(|a| a.parse().ok()).unwrap_or(60);
    let method = if args.iter().any(|a| a == "lbfgs") { estimator::GdMethod::Lbfgs } else { estimator::GdMethod::Auto };
    let p = estimator::scenario::thesis_like_problem(7, n_t);
    let mut starts = vec![
        (WarmStart::SdpBatched { batch_size: 10 }, SdpForm::Reduced),
        (WarmStart::SdpFullHorizon, SdpForm::Reduced),
        (WarmStart::Smoother, SdpForm::Reduced),
        (WarmStart::PriorMean, SdpForm::Reduced),
        (WarmStart::MultiStart { sdp_batch_size: Some(10) }, SdpForm::Reduced),
    ];
    if n_t <= 1000 {
        starts.insert(1, (WarmStart::SdpBatched { batch_size: 10 }, SdpForm::Split));
    }
    for (w, form) in starts {
        let s = SolveSettings {
            warm_start: w.clone(),
            sdp: SdpSettings { form, ..Default::default() },
            gd: estimator::GdSettings { method, ..Default::default() },
            ..Default::default()
        };
        let _ = estimator::solve(&p, &s, &Control::none(), &|_| {}).unwrap();
        let t = std::time::Instant::now();
        let sol = estimator::solve(&p, &s, &Control::none(), &|_| {}).unwrap();
        println!("{w:?} ({form:?} form): total {:.1} ms, J {:.9}", t.elapsed().as_secs_f64() * 1e3, sol.cost);
        for e in &sol.parts {
            println!(
                "  row {:?}: warm {:.2} ms, gd {:.2} ms ({} it, {:?}), posterior {:.2} ms, J_warm {:.3} J {:.9}, kept {}",
                e.rows,
                e.timings.warm_start_s * 1e3,
                e.timings.gd_s * 1e3,
                e.iterations,
                e.stop_reason,
                e.timings.posterior_s * 1e3,
                e.cost_warm_start,
                e.cost,
                e.warm_start
            );
            if e.starts.len() > 1 {
                for c in &e.starts {
                    println!("      {}: warm {:.2} ms, gd {:.2} ms, J {:.9}", c.warm_start, c.warm_start_s * 1e3, c.gd_s * 1e3, c.cost);
                }
            }
        }
    }
}
