//! Benchmarks of the SDP stage on the depth-like problem (thesis settings: n_x 6, n_y 1,
//! independent Σ_x = 5·I, σ_v = 0.01, random-walk prior Σ_θ0 = Σ_η = I, prior C = [1 … 1]).
//!
//! - `sdp_full/<n_T>`: full-horizon SDP, n_T = 10, 30, 60 (n_T = 100 is measured once with
//!   `examples/sdp_memory.rs`: it takes minutes);
//! - `sdp_batched/<n_T>/b<b>`: batched SDP, b = 1, 5, 10, n_T = 100, 1 000, 10 000, batches in
//!   parallel;
//! - `sdp_thesis/3rows_nT60_b10`: the service's constant overhead, three output rows (x, y,
//!   depth) of n_T = 60 solved in parallel, each batched with b = 10.
//!
//! - `sdp_forms/...`: the same SDPs in the exact forms of `SdpForm` (reduced: S eliminated,
//!   second-order cones only; split: the first LMI split, S as an N × N PSD cone): the thesis
//!   case, and full-horizon / batched solves up to the 1-hour survey (n_T = 24 000).
//!
//! `cargo bench --workspace --bench sdp [-- <filter>]`
#![allow(non_snake_case)]

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use estimator::problem::Problem;
use estimator::scenario::{SurveyCovariance, survey_line_problem};
use estimator::settings::SdpForm;
use estimator::{Control, SdpSettings};
use rayon::prelude::*;

/// One output row of the survey line (`estimator::scenario::survey_line_problem`): 0 = x, 1 = y,
/// 2 = range to the seabed.
fn depth_problem(seed: u64, n_t: usize, row: usize) -> Problem {
    survey_line_problem(seed, n_t, row, SurveyCovariance::Independent)
}

fn settings() -> SdpSettings {
    SdpSettings { memory_budget_bytes: 16 << 30, parallel_batches: true, ..SdpSettings::default() }
}

fn bench_full(c: &mut Criterion) {
    let mut g = c.benchmark_group("sdp_full");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(5));
    for n_t in [10, 30, 60] {
        let p = depth_problem(1, n_t, 2);
        g.bench_function(format!("{n_t}"), |b| {
            b.iter(|| black_box(estimator::sdp::warm_start(&p, None, &settings(), &Control::none()).unwrap()))
        });
    }
    g.finish();
}

fn bench_batched(c: &mut Criterion) {
    let mut g = c.benchmark_group("sdp_batched");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(5));
    for n_t in [100, 1_000, 10_000] {
        let p = depth_problem(1, n_t, 2);
        for bs in [1, 5, 10] {
            g.bench_function(format!("{n_t}/b{bs}"), |b| {
                b.iter(|| black_box(estimator::sdp::warm_start(&p, Some(bs), &settings(), &Control::none()).unwrap()))
            });
        }
    }
    g.finish();
}

fn bench_thesis(c: &mut Criterion) {
    let mut g = c.benchmark_group("sdp_thesis");
    g.sample_size(20);
    let rows: Vec<Problem> = (0..3).map(|r| depth_problem(1 + r as u64, 60, r)).collect();
    g.bench_function("3rows_nT60_b10", |b| {
        b.iter(|| {
            let out: Vec<_> = rows
                .par_iter()
                .map(|p| estimator::sdp::warm_start(p, Some(10), &settings(), &Control::none()).unwrap())
                .collect();
            black_box(out)
        })
    });
    g.finish();
}

fn bench_forms(c: &mut Criterion) {
    let mut g = c.benchmark_group("sdp_forms");
    g.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(5));
    let rows: Vec<Problem> = (0..3).map(|r| depth_problem(1 + r as u64, 60, r)).collect();
    for form in [SdpForm::Reduced, SdpForm::Split] {
        let s = SdpSettings { form, ..settings() };
        g.bench_function(format!("3rows_nT60_b10/{form:?}"), |b| {
            b.iter(|| {
                let out: Vec<_> =
                    rows.par_iter().map(|p| estimator::sdp::warm_start(p, Some(10), &s, &Control::none()).unwrap()).collect();
                black_box(out)
            })
        });
        g.bench_function(format!("3rows_nT60_full/{form:?}"), |b| {
            b.iter(|| {
                let out: Vec<_> =
                    rows.par_iter().map(|p| estimator::sdp::warm_start(p, None, &s, &Control::none()).unwrap()).collect();
                black_box(out)
            })
        });
    }
    // the thesis-size job (100 samples, 3 rows): one Clarabel setup per batch vs one shared by
    // consecutive batches, and a tolerance matched to a warm start
    let rows: Vec<Problem> = (0..3).map(|r| depth_problem(1 + r as u64, 100, r)).collect();
    let variants = [
        ("fresh_setup", SdpSettings { reuse_solver: false, ..settings() }),
        ("reused_setup", settings()),
        ("reused_setup_tol1e-5", SdpSettings { tol_gap_abs: 1e-5, tol_gap_rel: 1e-5, tol_feas: 1e-5, ..settings() }),
    ];
    for (name, s) in &variants {
        g.bench_function(format!("3rows_nT100_b10/Reduced/{name}"), |b| {
            b.iter(|| {
                let out: Vec<_> =
                    rows.par_iter().map(|p| estimator::sdp::warm_start(p, Some(10), s, &Control::none()).unwrap()).collect();
                black_box(out)
            })
        });
    }
    g.bench_function("3rows_nT100_full/Reduced", |b| {
        b.iter(|| {
            let out: Vec<_> =
                rows.par_iter().map(|p| estimator::sdp::warm_start(p, None, &settings(), &Control::none()).unwrap()).collect();
            black_box(out)
        })
    });
    for n_t in [1_000, 24_000] {
        let p = depth_problem(1, n_t, 2);
        g.bench_function(format!("{n_t}/full/Reduced"), |b| {
            b.iter(|| black_box(estimator::sdp::warm_start(&p, None, &settings(), &Control::none()).unwrap()))
        });
        for (name, s) in &variants {
            g.bench_function(format!("{n_t}/b10/Reduced/{name}"), |b| {
                b.iter(|| black_box(estimator::sdp::warm_start(&p, Some(10), s, &Control::none()).unwrap()))
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench_thesis, bench_full, bench_batched, bench_forms);
criterion_main!(benches);
