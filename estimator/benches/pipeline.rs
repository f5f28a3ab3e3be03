//! End to end: the thesis-size problem (6 states, 3 output rows x / y / depth, n_T = 60,
//! batched SDP with b = 10, then GD, then the Laplace posterior), as the service runs it.
//!
//! `cargo bench -p sdpgd-estimator --bench pipeline`

use criterion::{Criterion, criterion_group, criterion_main};
use estimator::scenario::thesis_like_problem;
use estimator::{Control, SolveSettings, WarmStart};

fn pipeline(c: &mut Criterion) {
    let mut g = c.benchmark_group("pipeline_thesis_size");
    g.sample_size(20);
    for (name, warm_start) in [
        ("sdp_batched10", WarmStart::SdpBatched { batch_size: 10 }),
        ("prior_mean", WarmStart::PriorMean),
    ] {
        let problem = thesis_like_problem(7, 60);
        let settings = SolveSettings { warm_start, ..SolveSettings::default() };
        g.bench_function(name, |b| {
            b.iter(|| estimator::solve(&problem, &settings, &Control::none(), &|_| {}).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, pipeline);
criterion_main!(benches);
