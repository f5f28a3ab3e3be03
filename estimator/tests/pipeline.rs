//! The whole pipeline (`estimator::solve`): warm starts agree, GD never ends above its warm
//! start, rows are stacked, progress / cancellation / time limits work, results are bit-for-bit
//! reproducible, and bad inputs give typed errors.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use estimator::scenario::{depth_problem, thesis_like_problem};
use estimator::testing::synthetic_example;
use estimator::{
    CancelToken, Control, EstimatorError, MeasurementNoise, PerStep, Problem, ProblemError, ProgressEvent, RowMode,
    SolveSettings, Stage, StopReason, WarmStart,
};
use faer::Mat;

fn solve(p: &Problem, s: &SolveSettings) -> estimator::Solution {
    estimator::solve(p, s, &Control::none(), &|_| {}).unwrap()
}

fn with(warm_start: WarmStart) -> SolveSettings {
    SolveSettings { warm_start, ..SolveSettings::default() }
}

#[test]
fn batched_and_full_horizon_warm_starts_reach_the_same_cost_on_30_steps() {
    for (problem, batches) in [(depth_problem(3, 30, 0.1), 3), (synthetic_example(5, 15).0, 2)] {
        let joint = |w| SolveSettings { rows: RowMode::Joint, posterior: false, ..with(w) };
        let full = solve(&problem, &joint(WarmStart::SdpFullHorizon));
        let batched = solve(&problem, &joint(WarmStart::SdpBatched { batch_size: 10 }));
        let prior = solve(&problem, &joint(WarmStart::PriorMean));
        let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(1.0);
        assert!(rel(full.cost, batched.cost) < 1e-6, "full {} vs batched {}", full.cost, batched.cost);
        assert!(rel(full.cost, prior.cost) < 1e-6, "full {} vs prior-mean start {}", full.cost, prior.cost);
        for s in [&full, &batched, &prior] {
            for part in &s.parts {
                assert!(part.cost <= part.cost_warm_start, "GD ended above its warm start: {} > {}", part.cost, part.cost_warm_start);
            }
        }
        assert!(full.parts[0].sdp.as_ref().unwrap().batch_size.is_none());
        assert_eq!(batched.parts[0].sdp.as_ref().unwrap().batches, batches);
    }
}

#[test]
fn rows_are_solved_separately_and_stacked() {
    let problem = thesis_like_problem(11, 24);
    let parts = Mutex::new(Vec::new());
    let solution = estimator::solve(&problem, &with(WarmStart::SdpBatched { batch_size: 8 }), &Control::none(), &|e| {
        parts.lock().unwrap().push(e.rows.clone())
    })
    .unwrap();
    let mut seen = parts.into_inner().unwrap();
    seen.sort();
    assert_eq!(seen, vec![vec![0], vec![1], vec![2]]);
    assert_eq!(solution.parts.len(), 3);
    assert_eq!((solution.theta.nrows(), solution.theta.ncols()), (24, 18));
    // Each stacked row equals the row problem solved on its own.
    for i in 0..3 {
        let alone = solve(&problem.row(i), &with(WarmStart::SdpBatched { batch_size: 8 }));
        for k in 0..24 {
            for j in 0..6 {
                assert_eq!(solution.theta[(k, i * 6 + j)].to_bits(), alone.theta[(k, j)].to_bits());
            }
            assert_eq!(solution.predicted[(k, i)].to_bits(), alone.predicted[(k, 0)].to_bits());
        }
    }
    let total: f64 = solution.parts.iter().map(|p| p.cost).sum();
    assert_eq!(solution.cost, total);
    // The reconstruction carries error bars.
    let sd = solution.predicted_std.as_ref().expect("posterior requested by default");
    assert!((0..24).all(|k| (0..3).all(|i| sd[(k, i)].is_finite() && sd[(k, i)] > 0.0)));
}

#[test]
fn same_input_same_output_bit_for_bit() {
    let problem = thesis_like_problem(2, 40);
    let s = with(WarmStart::SdpBatched { batch_size: 5 });
    let a = solve(&problem, &s);
    let b = solve(&problem, &s);
    let bits = |m: &Mat<f64>| (0..m.nrows()).flat_map(|k| (0..m.ncols()).map(move |j| (k, j))).map(|(k, j)| m[(k, j)].to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.theta), bits(&b.theta));
    assert_eq!(bits(&a.predicted), bits(&b.predicted));
    assert_eq!(a.cost.to_bits(), b.cost.to_bits());
}

#[test]
fn progress_reports_every_row_and_stage() {
    let problem = thesis_like_problem(4, 20);
    let events = Mutex::new(Vec::<ProgressEvent>::new());
    let progress = |e: &ProgressEvent| events.lock().unwrap().push(e.clone());
    let ctl = Control::new(&progress, CancelToken::new(), None);
    estimator::solve(&problem, &with(WarmStart::SdpBatched { batch_size: 10 }), &ctl, &|_| {}).unwrap();
    let events = events.into_inner().unwrap();
    for row in 0..3 {
        for stage in [Stage::Sdp, Stage::Gd] {
            assert!(events.iter().any(|e| e.row == Some(row) && e.stage == stage), "no {stage:?} event for row {row}");
        }
    }
    // GD costs reported for one row never increase.
    let gd: Vec<f64> = events.iter().filter(|e| e.row == Some(2) && e.stage == Stage::Gd).map(|e| e.cost).collect();
    assert!(gd.windows(2).all(|w| w[1] <= w[0] + 1e-12 * w[0].abs()), "{gd:?}");
}

#[test]
fn cancellation_stops_the_solve() {
    let problem = depth_problem(1, 2000, 0.1);
    let token = CancelToken::new();
    let seen = AtomicUsize::new(0);
    let t2 = token.clone();
    let progress = move |e: &ProgressEvent| {
        if e.stage == Stage::Gd && seen.fetch_add(1, Ordering::Relaxed) == 2 {
            t2.cancel();
        }
    };
    let ctl = Control::new(&progress, token, None);
    let settings = SolveSettings { gd: estimator::GdSettings { method: estimator::GdMethod::Lbfgs, ..Default::default() }, ..with(WarmStart::PriorMean) };
    let t0 = Instant::now();
    let r = estimator::solve(&problem, &settings, &ctl, &|_| {});
    assert_eq!(r.unwrap_err(), EstimatorError::Cancelled);
    assert!(t0.elapsed() < Duration::from_secs(5));

    // Cancelled before the start: the SDP stage notices too.
    let token = CancelToken::new();
    token.cancel();
    let progress = |_: &ProgressEvent| {};
    let ctl = Control::new(&progress, token, None);
    let r = estimator::solve(&depth_problem(1, 50, 0.1), &with(WarmStart::SdpFullHorizon), &ctl, &|_| {});
    assert_eq!(r.unwrap_err(), EstimatorError::Cancelled);
}

#[test]
fn a_wall_time_limit_returns_the_best_point_so_far() {
    let problem = depth_problem(9, 20_000, 0.1);
    let settings = SolveSettings {
        time_limit_s: Some(0.05),
        posterior: false,
        gd: estimator::GdSettings { method: estimator::GdMethod::Lbfgs, grad_tol: 0.0, cost_rel_tol: 0.0, ..Default::default() },
        ..with(WarmStart::PriorMean)
    };
    let t0 = Instant::now();
    let s = solve(&problem, &settings);
    assert!(t0.elapsed() < Duration::from_secs(3), "took {:?}", t0.elapsed());
    assert_eq!(s.parts[0].stop_reason, StopReason::TimeLimit);
    assert!(s.cost <= s.cost_warm_start);
}

#[test]
fn bad_inputs_give_typed_errors() {
    let good = depth_problem(1, 5, 0.1);
    let rebuild = |f: &dyn Fn(&mut Problem)| {
        let mut p = good.clone();
        f(&mut p);
        Problem::new(p.nominal_state, p.measurements, p.measurement_noise, p.state_covariance, p.prior, p.estimate_bias, p.sdp_scaling)
    };
    // shape
    let e = rebuild(&|p| p.nominal_state = Mat::zeros(4, 6)).unwrap_err();
    assert!(matches!(e, ProblemError::Length { ref field, expected: 5, found: 4 } if field == "nominal_state"), "{e}");
    // non-finite
    let e = rebuild(&|p| p.nominal_state[(2, 3)] = f64::NAN).unwrap_err();
    assert!(matches!(e, ProblemError::NonFinite { index: (2, 3), .. }), "{e}");
    let e = rebuild(&|p| p.measurements[(1, 0)] = f64::INFINITY).unwrap_err();
    assert!(matches!(e, ProblemError::NonFinite { step: Some(1), .. }), "{e}");
    // not positive definite: names the field and the eigenvalue
    let e = rebuild(&|p| p.measurement_noise = MeasurementNoise::Blocks(PerStep::Constant(Mat::from_fn(1, 1, |_, _| -2.0)))).unwrap_err();
    match &e {
        ProblemError::NotPositiveDefinite { field, min_eigenvalue, .. } => {
            assert_eq!(field, "measurement_noise");
            assert!((min_eigenvalue + 2.0).abs() < 1e-12);
        }
        other => panic!("{other}"),
    }
    assert!(e.to_string().contains("measurement_noise") && e.to_string().contains("-2"), "{e}");
    // not symmetric, per step
    let e = rebuild(&|p| {
        let mut b: Vec<Mat<f64>> = (0..5).map(|_| Mat::identity(6, 6)).collect();
        b[3][(0, 1)] = 0.5;
        p.state_covariance = estimator::StateCovariance::Independent { blocks: PerStep::Varying(b) };
    })
    .unwrap_err();
    assert!(matches!(e, ProblemError::NotSymmetric { step: Some(3), .. }), "{e}");
    // empty horizon and all-missing data
    let e = rebuild(&|p| {
        p.measurements = Mat::zeros(0, 1);
        p.nominal_state = Mat::zeros(0, 6);
    })
    .unwrap_err();
    assert!(matches!(e, ProblemError::EmptyHorizon { .. }), "{e}");
    let e = rebuild(&|p| p.measurements = Mat::from_fn(5, 1, |_, _| f64::NAN)).unwrap_err();
    assert!(matches!(e, ProblemError::Invalid { ref field, .. } if field == "measurements"), "{e}");
    // settings
    let s = SolveSettings { warm_start: WarmStart::SdpBatched { batch_size: 0 }, ..SolveSettings::default() };
    let e = estimator::solve(&good, &s, &Control::none(), &|_| {}).unwrap_err();
    assert!(matches!(e, EstimatorError::Settings(ref s) if s.field == "warm_start.batch_size"), "{e}");
    let s = with(WarmStart::Given { theta: vec![1.0; 3] });
    let e = estimator::solve(&good, &s, &Control::none(), &|_| {}).unwrap_err();
    assert!(matches!(e, EstimatorError::Settings(ref s) if s.field == "warm_start.theta"), "{e}");
}

#[test]
fn missing_samples_are_skipped_not_replaced() {
    let mut p = depth_problem(6, 30, 0.1);
    let full = solve(&p, &with(WarmStart::PriorMean));
    for k in [4, 5, 17] {
        p.measurements[(k, 0)] = f64::NAN;
    }
    p.validate().unwrap();
    let gappy = solve(&p, &with(WarmStart::PriorMean));
    assert!(gappy.cost.is_finite() && gappy.cost != full.cost, "three fewer likelihood terms: {} vs {}", gappy.cost, full.cost);
    // The reconstruction exists at the missing steps (from the model), not copied from anywhere.
    assert!(gappy.predicted[(5, 0)].is_finite());
}
