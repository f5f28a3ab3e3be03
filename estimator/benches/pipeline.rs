//! End to end: the thesis-size job (6 states, 3 output rows x / y / depth solved separately in
//! parallel, n_T = 100 samples, warm start, then GD, then the Laplace posterior), as the service
//! runs it, per warm start; the same pipeline on the 1-hour survey line (n_T = 24 000, about an
//! hour at the beam rate); and the SDP-GD authors' synthetic example at n_T = 60 solved jointly
//! (`synthetic_nT60`, propagated covariance: the PSD form of the SDP).
//!
//! `cargo bench --workspace --bench pipeline [-- <filter>]`
//!
//! Variants of the SDP start: `sdp_batched10` (the default: reduced form, one Clarabel setup
//! shared by consecutive batches), `…_fresh_setup` (a new Clarabel setup per batch, the state
//! before that change), `…_split_form` (the N × N PSD form), `…_tol1e-5` (Clarabel's gap and
//! feasibility tolerances 1e-5 instead of 1e-8: the warm start is refined by GD anyway).

use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use estimator::scenario::thesis_like_problem;
use estimator::settings::SdpForm;
use estimator::{Control, RowMode, SdpSettings, SolveSettings, WarmStart};

fn sdp(form: SdpForm, reuse_solver: bool, tol: f64) -> SdpSettings {
    SdpSettings { form, reuse_solver, tol_gap_abs: tol, tol_gap_rel: tol, tol_feas: tol, ..SdpSettings::default() }
}

fn warm_starts() -> Vec<(&'static str, WarmStart, SdpSettings)> {
    let b10 = WarmStart::SdpBatched { batch_size: 10 };
    vec![
        ("sdp_batched10", b10.clone(), sdp(SdpForm::Reduced, true, 1e-8)),
        ("sdp_batched10_fresh_setup", b10.clone(), sdp(SdpForm::Reduced, false, 1e-8)),
        ("sdp_batched10_tol1e-5", b10.clone(), sdp(SdpForm::Reduced, true, 1e-5)),
        ("sdp_batched10_split_form", b10, sdp(SdpForm::Split, false, 1e-8)),
        ("sdp_full_horizon", WarmStart::SdpFullHorizon, sdp(SdpForm::Reduced, true, 1e-8)),
        ("smoother", WarmStart::Smoother, SdpSettings::default()),
        ("prior_mean", WarmStart::PriorMean, SdpSettings::default()),
        ("multi_start", WarmStart::MultiStart { sdp_batch_size: Some(10) }, SdpSettings::default()),
    ]
}

fn pipeline(c: &mut Criterion) {
    let mut g = c.benchmark_group("pipeline_thesis_size");
    g.sample_size(20).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    let problem = thesis_like_problem(7, 100);
    for (name, warm_start, sdp) in warm_starts() {
        let settings = SolveSettings { warm_start, sdp, ..SolveSettings::default() };
        g.bench_function(name, |b| b.iter(|| estimator::solve(&problem, &settings, &Control::none(), &|_| {}).unwrap()));
    }
    g.finish();
}

fn pipeline_hour(c: &mut Criterion) {
    let mut g = c.benchmark_group("pipeline_hour");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(10));
    let problem = thesis_like_problem(7, 24_000);
    for (name, warm_start, sdp) in warm_starts() {
        if sdp.form == SdpForm::Split || name == "multi_start" {
            continue; // the split form is minutes here; the multi-start is the sum of the others
        }
        let settings = SolveSettings { warm_start, sdp, ..SolveSettings::default() };
        g.bench_function(name, |b| b.iter(|| estimator::solve(&problem, &settings, &Control::none(), &|_| {}).unwrap()));
    }
    g.finish();
}

fn pipeline_synthetic(c: &mut Criterion) {
    let mut g = c.benchmark_group("pipeline_synthetic_nT60_joint");
    g.sample_size(10).warm_up_time(Duration::from_secs(1)).measurement_time(Duration::from_secs(10));
    let (problem, _) = estimator::testing::synthetic_example(1, 60);
    for (name, warm_start, sdp) in warm_starts() {
        // the propagated model has no reduced or split form: the batched SDP is the PSD form,
        // and the full-horizon one takes minutes
        if sdp.form == SdpForm::Split || name == "sdp_full_horizon" || name == "sdp_batched10_fresh_setup" {
            continue;
        }
        let settings = SolveSettings { warm_start, sdp, rows: RowMode::Joint, ..SolveSettings::default() };
        g.bench_function(name, |b| b.iter(|| estimator::solve(&problem, &settings, &Control::none(), &|_| {}).unwrap()));
    }
    g.finish();
}

criterion_group!(benches, pipeline, pipeline_synthetic, pipeline_hour);
criterion_main!(benches);
