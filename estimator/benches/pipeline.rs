//! End to end: the thesis-size problem (6 states, 3 output rows x / y / depth, n_T = 60, warm
//! start, then GD, then the Laplace posterior), as the service runs it, per warm start; and the
//! same pipeline on the 1-hour survey line (n_T = 24 000, about an hour at the beam rate).
//!
//! `cargo bench -p sdpgd-estimator --bench pipeline [-- <filter>]`

use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use estimator::scenario::thesis_like_problem;
use estimator::settings::SdpForm;
use estimator::{Control, SdpSettings, SolveSettings, WarmStart};

fn warm_starts() -> Vec<(&'static str, WarmStart, SdpForm)> {
    vec![
        ("sdp_batched10", WarmStart::SdpBatched { batch_size: 10 }, SdpForm::Reduced),
        ("sdp_batched10_split_form", WarmStart::SdpBatched { batch_size: 10 }, SdpForm::Split),
        ("sdp_full_horizon", WarmStart::SdpFullHorizon, SdpForm::Reduced),
        ("smoother", WarmStart::Smoother, SdpForm::Reduced),
        ("prior_mean", WarmStart::PriorMean, SdpForm::Reduced),
        ("multi_start", WarmStart::MultiStart { sdp_batch_size: Some(10) }, SdpForm::Reduced),
    ]
}

fn pipeline(c: &mut Criterion) {
    let mut g = c.benchmark_group("pipeline_thesis_size");
    g.sample_size(20);
    let problem = thesis_like_problem(7, 60);
    for (name, warm_start, form) in warm_starts() {
        let settings = SolveSettings { warm_start, sdp: SdpSettings { form, ..SdpSettings::default() }, ..SolveSettings::default() };
        g.bench_function(name, |b| b.iter(|| estimator::solve(&problem, &settings, &Control::none(), &|_| {}).unwrap()));
    }
    g.finish();
}

fn pipeline_hour(c: &mut Criterion) {
    let mut g = c.benchmark_group("pipeline_hour");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(10));
    let problem = thesis_like_problem(7, 24_000);
    for (name, warm_start, form) in warm_starts() {
        if form == SdpForm::Split || name == "multi_start" {
            continue; // the split form is minutes here; the multi-start is the sum of the others
        }
        let settings = SolveSettings { warm_start, sdp: SdpSettings { form, ..SdpSettings::default() }, ..SolveSettings::default() };
        g.bench_function(name, |b| b.iter(|| estimator::solve(&problem, &settings, &Control::none(), &|_| {}).unwrap()));
    }
    g.finish();
}

criterion_group!(benches, pipeline, pipeline_hour);
criterion_main!(benches);
