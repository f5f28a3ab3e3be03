//! Integration tests of the SDP stage (`estimator::sdp`): every constraint checked at the
//! solution with dense linear algebra written here, invariances that must hold (scaling
//! congruence, batching, parallelism), the memory guard, cancellation, deadlines and errors.
#![allow(non_snake_case)]

use std::sync::Mutex;
use std::time::{Duration, Instant};

use estimator::problem::{Prior, Problem, StateCovariance};
use estimator::sdp::{self, SdpSolution};
use estimator::testing::{CovarianceKind, PriorKind, RandomProblemSpec, random_problem};
use estimator::{CancelToken, Control, EstimatorError, ProgressEvent, SdpSettings, Stage};
use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, Side};

// ---------------------------------------------------------------- dense references

fn spd_inverse(m: &Mat<f64>) -> Mat<f64> {
    m.llt(Side::Lower).expect("SPD").inverse()
}

fn min_eig(m: &Mat<f64>) -> f64 {
    let n = m.nrows();
    let sym = Mat::from_fn(n, n, |i, j| 0.5 * (m[(i, j)] + m[(j, i)]));
    sym.self_adjoint_eigenvalues(Side::Lower).unwrap()[0]
}

fn logdet_spd(m: &Mat<f64>) -> f64 {
    let l = m.llt(Side::Lower).expect("SPD");
    let L = l.L();
    (0..m.nrows()).map(|i| 2.0 * L[(i, i)].ln()).sum()
}

/// Σ_x over the horizon, densely (propagated: Cov(x_k, x_l) = A_{k−1}…A_l P_l for k ≥ l).
fn dense_state_cov(p: &Problem) -> Mat<f64> {
    let (n_t, n_x) = (p.n_t(), p.n_x());
    match &p.state_covariance {
        StateCovariance::Independent { blocks } => Mat::from_fn(n_t * n_x, n_t * n_x, |r, c| {
            if r / n_x == c / n_x { blocks.at(r / n_x)[(r % n_x, c % n_x)] } else { 0.0 }
        }),
        StateCovariance::Propagated { transition, initial, process_noise } => {
            let mut ps = vec![initial.clone()];
            for k in 0..n_t - 1 {
                let a = transition.at(k);
                ps.push(a * &ps[k] * a.transpose() + process_noise.at(k));
            }
            let mut s = Mat::zeros(n_t * n_x, n_t * n_x);
            for l in 0..n_t {
                let mut phi = Mat::<f64>::identity(n_x, n_x);
                for k in l..n_t {
                    if k > l {
                        phi = transition.at(k - 1) * &phi;
                    }
                    let c = &phi * &ps[l];
                    for i in 0..n_x {
                        for j in 0..n_x {
                            s[(k * n_x + i, l * n_x + j)] = c[(i, j)];
                            s[(l * n_x + j, k * n_x + i)] = c[(i, j)];
                        }
                    }
                }
            }
            s
        }
        StateCovariance::Dense(m) => m.clone(),
    }
}

/// Σ_θ densely (random walk: Cov(θ_k, θ_l) = Σ_θ0 + Σ_{j<min(k,l)} Σ_η,j).
fn dense_prior_cov(p: &Problem) -> Mat<f64> {
    let (n_t, n) = (p.n_t(), p.n_theta());
    match &p.prior {
        Prior::RandomWalk { initial_cov, step_cov, .. } => {
            let mut cum = vec![initial_cov.clone()];
            for k in 0..n_t - 1 {
                cum.push(&cum[k] + step_cov.at(k));
            }
            Mat::from_fn(n_t * n, n_t * n, |r, c| cum[(r / n).min(c / n)][(r % n, c % n)])
        }
        Prior::Dense { cov, .. } => cov.clone(),
    }
}

/// Everything needed to check a solution, formed densely from the problem.
struct Dense {
    C: Mat<f64>,
    sigma_v: Mat<f64>,
    sigma_x: Mat<f64>,
    r: Vec<f64>,
    prior: f64,
}

fn dense_at(p: &Problem, sol: &SdpSolution) -> Dense {
    let (n_t, n_x, n_y) = (p.n_t(), p.n_x(), p.n_y());
    let n_theta = n_x * n_y;
    let obs = &sol.observed;
    let N = obs.len();
    assert_eq!(N, p.n_observed());
    let th = &sol.theta;
    let C = Mat::from_fn(N, n_t * n_x, |a, col| {
        let (k, i) = obs[a];
        if col / n_x == k { th[k * n_theta + i * n_x + col % n_x] } else { 0.0 }
    });
    let sigma_v = Mat::from_fn(N, N, |a, c| {
        let ((k1, i1), (k2, i2)) = (obs[a], obs[c]);
        if k1 == k2 { p.measurement_noise.block(k1, n_y)[(i1, i2)] } else { 0.0 }
    });
    let r: Vec<f64> = obs
        .iter()
        .map(|&(k, i)| {
            p.measurements[(k, i)]
                - (0..n_x).map(|j| th[k * n_theta + i * n_x + j] * p.nominal_state[(k, j)]).sum::<f64>()
                - sol.bias[i]
        })
        .collect();
    let mu = p.prior.mean_vector();
    let d: Vec<f64> = th.iter().zip(&mu).map(|(a, b)| a - b).collect();
    let pinv = spd_inverse(&dense_prior_cov(p));
    let n = d.len();
    let prior = (0..n).map(|i| (0..n).map(|j| d[i] * pinv[(i, j)] * d[j]).sum::<f64>()).sum();
    Dense { C, sigma_v, sigma_x: dense_state_cov(p), r, prior }
}

fn quad_inv(m: &Mat<f64>, r: &[f64]) -> f64 {
    let mi = spd_inverse(m);
    let n = r.len();
    (0..n).map(|i| (0..n).map(|j| r[i] * mi[(i, j)] * r[j]).sum::<f64>()).sum()
}

/// Check every constraint of the SDP at `sol` and the properties a solution must have.
fn check_solution(p: &Problem, sol: &SdpSolution) {
    assert_eq!(sol.status, "Solved", "status");
    let d = dense_at(p, sol);
    let N = sol.observed.len();
    let S = &sol.s_matrix;
    let tol = 1e-6;
    // LMI 1 as written, with 10^p
    let pw = p.sdp_scaling.exponent();
    let (f1, f2) = (10f64.powf(pw), 10f64.powf(-pw));
    let sxi = spd_inverse(&d.sigma_x);
    let d1 = N + sxi.nrows();
    let G1 = Mat::from_fn(d1, d1, |a, c| match (a < N, c < N) {
        (true, true) => f1 * (S[(a, c)] - d.sigma_v[(a, c)]),
        (true, false) => -d.C[(a, c - N)],
        (false, true) => -d.C[(c, a - N)],
        (false, false) => f2 * sxi[(a - N, c - N)],
    });
    let e1 = min_eig(&G1);
    assert!(e1 >= -tol * G1.norm_max().max(1.0), "LMI 1 min eigenvalue {e1:e}");
    // S ⪰ Σ_y(θ) = C Σ_x Cᵀ + Σ_v
    let sigma_y = &d.C * &d.sigma_x * d.C.transpose() + &d.sigma_v;
    let e = min_eig(&(S - &sigma_y));
    assert!(e >= -tol * sigma_y.norm_max().max(1.0), "S − Σ_y min eigenvalue {e:e}");
    // LMI 2
    let G2 = Mat::from_fn(N + 1, N + 1, |a, c| match (a < N, c < N) {
        (true, true) => S[(a, c)],
        (true, false) => d.r[a],
        (false, true) => d.r[c],
        (false, false) => sol.gamma,
    });
    let e2 = min_eig(&G2);
    assert!(e2 >= -tol * G2.norm_max().max(1.0), "LMI 2 min eigenvalue {e2:e}");
    // γ ≥ rᵀS⁻¹r and β ≥ prior, both tight at the optimum (the objective pushes them down)
    let rsr = quad_inv(S, &d.r);
    assert!(sol.gamma >= rsr - 1e-6 * (1.0 + rsr), "γ {} < rᵀS⁻¹r {rsr}", sol.gamma);
    assert!(sol.gamma - rsr <= 1e-5 * (1.0 + rsr), "γ {} not tight (rᵀS⁻¹r {rsr})", sol.gamma);
    assert!(sol.beta >= d.prior - 1e-6 * (1.0 + d.prior), "β {} < prior {}", sol.beta, d.prior);
    assert!(sol.beta - d.prior <= 1e-5 * (1.0 + d.prior), "β {} not tight (prior {})", sol.beta, d.prior);
    if p.sdp_scaling.matrix_scale.is_none() {
        // the reported objective is tr(S) − N + γ + β, and it bounds log det S + rᵀS⁻¹r + prior
        let tr: f64 = (0..N).map(|a| S[(a, a)]).sum();
        let obj = tr - N as f64 + sol.gamma + sol.beta;
        assert!((sol.objective - obj).abs() <= 1e-9 * obj.abs().max(1.0), "objective {} vs {obj}", sol.objective);
        let lower = logdet_spd(S) + rsr + d.prior;
        assert!(sol.objective >= lower - 1e-6 * lower.abs().max(1.0), "objective {} < {lower}", sol.objective);
        // optimality against a feasible point: θ = μ_θ (b = 0), S = Σ_y(μ), γ = rᵀΣ_y⁻¹r, β = 0
        let mut at_mu = sol.clone();
        at_mu.theta = p.prior.mean_vector();
        at_mu.bias = vec![0.0; p.n_y()];
        let dm = dense_at(p, &at_mu);
        let sy = &dm.C * &dm.sigma_x * dm.C.transpose() + &dm.sigma_v;
        let feasible = (0..N).map(|a| sy[(a, a)]).sum::<f64>() - N as f64 + quad_inv(&sy, &dm.r);
        assert!(sol.objective <= feasible + 1e-6 * feasible.abs().max(1.0), "objective {} above a feasible point {feasible}", sol.objective);
    }
}

fn spec(n_t: usize, covariance: CovarianceKind, bias: bool, missing: f64) -> RandomProblemSpec {
    RandomProblemSpec { n_t, n_x: 3, n_y: 2, covariance, prior: PriorKind::RandomWalk, bias, missing_fraction: missing }
}

fn settings() -> SdpSettings {
    SdpSettings { parallel_batches: false, ..SdpSettings::default() }
}

fn full(p: &Problem) -> SdpSolution {
    sdp::solve_full_horizon(p, &settings(), &Control::none()).expect("SDP solves")
}

fn max_abs_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

// ---------------------------------------------------------------- constraints at the solution

#[test]
fn constraints_hold_independent_model() {
    for (seed, bias, missing) in [(1, false, 0.0), (2, true, 0.0), (3, true, 0.25), (4, false, 0.25)] {
        let p = random_problem(seed, spec(6, CovarianceKind::Independent, bias, missing));
        check_solution(&p, &full(&p));
    }
}

#[test]
fn constraints_hold_single_output_independent_model() {
    // one output per step: the first LMI is solved in its exact split form, checked here whole
    for (seed, bias, missing) in [(5, false, 0.0), (6, true, 0.3)] {
        let p = random_problem(seed, RandomProblemSpec { n_y: 1, ..spec(8, CovarianceKind::Independent, bias, missing) });
        check_solution(&p, &full(&p));
    }
}

#[test]
fn constraints_hold_propagated_model() {
    for (seed, bias, missing) in [(11, false, 0.0), (12, true, 0.0), (13, true, 0.25), (14, false, 0.25)] {
        let p = random_problem(seed, spec(6, CovarianceKind::Propagated, bias, missing));
        check_solution(&p, &full(&p));
    }
}

#[test]
fn constraints_hold_dense_models() {
    let mut s = spec(5, CovarianceKind::Dense, true, 0.2);
    s.prior = PriorKind::Dense;
    let p = random_problem(21, s);
    check_solution(&p, &full(&p));
}

#[test]
fn missing_samples_are_dropped_from_s() {
    let p = random_problem(3, spec(6, CovarianceKind::Independent, true, 0.25));
    let sol = full(&p);
    assert!(p.n_observed() < 12, "the test problem must have missing samples");
    assert_eq!(sol.s_matrix.nrows(), p.n_observed());
    assert!(sol.observed.iter().all(|&(k, i)| p.measurements[(k, i)].is_finite()));
}

// ---------------------------------------------------------------- invariances

#[test]
fn desired_snr_is_a_congruence() {
    for cov in [CovarianceKind::Independent, CovarianceKind::Propagated] {
        let mut p = random_problem(31, spec(5, cov, true, 0.0));
        if cov == CovarianceKind::Independent {
            p = p.row(1); // one output: the split form of the first LMI
        }
        let base = full(&p);
        for snr in [5.0, 30.0] {
            p.sdp_scaling.desired_snr = snr;
            let s = full(&p);
            assert_eq!(s.status, "Solved", "snr {snr}");
            let dt = max_abs_diff(&s.theta, &base.theta);
            assert!(dt < 1e-4, "{cov:?}: θ at desiredSnr {snr} differs from 15 by {dt:e}");
            assert!(max_abs_diff(&s.bias, &base.bias) < 1e-4);
            assert!((s.objective - base.objective).abs() < 1e-5 * base.objective.abs().max(1.0));
        }
    }
}

#[test]
fn one_batch_equals_full_horizon() {
    for cov in [CovarianceKind::Independent, CovarianceKind::Propagated] {
        let p = random_problem(41, spec(6, cov, true, 0.2));
        let f = sdp::warm_start(&p, None, &settings(), &Control::none()).unwrap();
        let b = sdp::warm_start(&p, Some(6), &settings(), &Control::none()).unwrap();
        let d = max_abs_diff(&f.z, &b.z);
        assert!(d < 1e-7, "{cov:?}: batched with b = n_T differs by {d:e}");
        assert_eq!(b.report.batches, 1);
        assert_eq!(f.report.batch_size, None);
        assert_eq!(b.report.batch_size, Some(6));
        assert!((f.report.objective - b.report.objective).abs() < 1e-7 * f.report.objective.abs().max(1.0));
    }
}

#[test]
fn parallel_batches_equal_serial_bit_for_bit() {
    let p = random_problem(51, spec(17, CovarianceKind::Propagated, true, 0.1));
    let serial = sdp::warm_start(&p, Some(4), &settings(), &Control::none()).unwrap();
    let par = SdpSettings { parallel_batches: true, ..SdpSettings::default() };
    for _ in 0..3 {
        let o = sdp::warm_start(&p, Some(4), &par, &Control::none()).unwrap();
        assert_eq!(o.z, serial.z);
        assert_eq!(o.report.objective, serial.report.objective);
        assert_eq!(o.report.iterations, serial.report.iterations);
    }
    assert_eq!(serial.report.batches, 5);
}

#[test]
fn batched_result_is_the_concatenation_of_marginal_sdps() {
    let p = random_problem(61, spec(7, CovarianceKind::Propagated, true, 0.0));
    let out = sdp::warm_start(&p, Some(3), &settings(), &Control::none()).unwrap();
    let n_theta = p.n_theta();
    let mut biases = vec![0.0; p.n_y()];
    let mut status_sum = 0;
    for (i, (k0, len)) in [(0usize, 3usize), (3, 3), (6, 1)].into_iter().enumerate() {
        let sub = sdp::batch_problem(&p, k0, len);
        assert_eq!(sub.n_t(), len);
        let s = full(&sub);
        check_solution(&sub, &s);
        let d = max_abs_diff(&out.z[k0 * n_theta..(k0 + len) * n_theta], &s.theta);
        assert!(d < 1e-7, "batch {i} θ differs by {d:e}");
        for (b, v) in biases.iter_mut().zip(&s.bias) {
            *b += v / 3.0;
        }
        status_sum += s.iterations;
    }
    let db = max_abs_diff(&out.z[7 * n_theta..], &biases);
    assert!(db < 1e-7, "bias warm start is not the mean of the batch biases ({db:e})");
    assert_eq!(out.report.iterations, status_sum);
}

// ---------------------------------------------------------------- memory guard

#[test]
fn tiny_budget_refuses_and_suggests_a_batch_that_fits() {
    let p = random_problem(71, spec(30, CovarianceKind::Independent, false, 0.0));
    let budget = sdp::estimate_memory_bytes(&p, Some(4), false).bytes + 1;
    let tight = SdpSettings { memory_budget_bytes: budget, parallel_batches: false, ..SdpSettings::default() };
    let err = sdp::warm_start(&p, None, &tight, &Control::none()).unwrap_err();
    let EstimatorError::SdpTooLarge { steps, estimated_bytes, budget_bytes, suggested_batch_size } = err else {
        panic!("expected SdpTooLarge, got {err:?}")
    };
    assert_eq!(steps, 30);
    assert_eq!(budget_bytes, budget);
    assert!(estimated_bytes > budget);
    assert!((4..30).contains(&suggested_batch_size), "suggested {suggested_batch_size}");
    let ok = sdp::warm_start(&p, Some(suggested_batch_size), &tight, &Control::none()).expect("suggested batch fits");
    assert_eq!(ok.report.status, "Solved");
    // one more step does not fit
    let err = sdp::warm_start(&p, Some(suggested_batch_size + 1), &tight, &Control::none()).unwrap_err();
    assert!(matches!(err, EstimatorError::SdpTooLarge { .. }), "{err:?}");
}

#[test]
fn memory_estimate_grows_with_the_horizon() {
    let sizes: Vec<u64> = [5, 10, 20, 40]
        .iter()
        .map(|&n| sdp::estimate_memory_bytes(&random_problem(1, spec(n, CovarianceKind::Independent, false, 0.0)), None, false).bytes)
        .collect();
    assert!(sizes.windows(2).all(|w| w[1] > w[0]), "{sizes:?}");
    // the dense cone blocks make it grow about like N⁴ for large N
    assert!(sizes[3] as f64 > 4.0 * sizes[2] as f64, "{sizes:?}");
}

// ---------------------------------------------------------------- control

#[test]
fn cancelled_token_gives_cancelled_promptly() {
    let p = random_problem(81, spec(8, CovarianceKind::Independent, false, 0.0));
    let cancel = CancelToken::new();
    cancel.cancel();
    let ctl = Control::new(&|_: &ProgressEvent| {}, cancel, None);
    let t = Instant::now();
    assert_eq!(sdp::warm_start(&p, None, &settings(), &ctl).unwrap_err(), EstimatorError::Cancelled);
    assert_eq!(sdp::warm_start(&p, Some(2), &settings(), &ctl).unwrap_err(), EstimatorError::Cancelled);
    assert!(t.elapsed() < Duration::from_millis(200));
}

#[test]
fn cancelling_during_a_solve_stops_it() {
    // a full-horizon SDP that takes seconds, cancelled from its progress callback after 2 IPM
    // iterations: Clarabel's termination callback must stop it at the next iteration
    let p = random_problem(82, RandomProblemSpec { n_t: 25, n_x: 3, n_y: 2, ..RandomProblemSpec::default() });
    let cancel = CancelToken::new();
    let c2 = cancel.clone();
    let seen = Mutex::new(Vec::new());
    let progress = |e: &ProgressEvent| {
        seen.lock().unwrap().push(e.iteration);
        if e.iteration >= 2 {
            c2.cancel();
        }
    };
    let ctl = Control::new(&progress, cancel, None);
    assert_eq!(sdp::warm_start(&p, None, &settings(), &ctl).unwrap_err(), EstimatorError::Cancelled);
    let seen = seen.into_inner().unwrap();
    // the reporter runs beside the solver: at most a few iterations after the request
    assert!(seen.len() <= 6, "iterations seen after cancelling: {seen:?}");
}

#[test]
fn progress_per_iteration_and_per_batch() {
    let p = random_problem(91, spec(9, CovarianceKind::Independent, false, 0.0));
    let events = Mutex::new(Vec::<ProgressEvent>::new());
    let progress = |e: &ProgressEvent| events.lock().unwrap().push(e.clone());
    let ctl = Control::new(&progress, CancelToken::new(), None);
    let o = sdp::warm_start(&p, None, &settings(), &ctl).unwrap();
    let ev = std::mem::take(&mut *events.lock().unwrap());
    assert!(ev.iter().all(|e| e.stage == Stage::Sdp));
    assert_eq!(ev.len() as u32, o.report.iterations + 1, "one event per IPM iteration (and the start)");
    let last = ev.last().unwrap();
    assert!((last.cost - o.report.objective).abs() < 1e-5 * o.report.objective.abs().max(1.0));

    let o = sdp::warm_start(&p, Some(4), &settings(), &ctl).unwrap();
    let ev = events.lock().unwrap().clone();
    assert_eq!(ev.iter().map(|e| e.iteration).collect::<Vec<_>>(), vec![1, 2, 3]);
    assert!((ev[2].cost - o.report.objective).abs() < 1e-9 * o.report.objective.abs().max(1.0));
}

#[test]
fn past_deadline_gives_max_time_status_not_an_error() {
    let p = random_problem(92, spec(6, CovarianceKind::Independent, false, 0.0));
    let ctl = Control::new(&|_: &ProgressEvent| {}, CancelToken::new(), Some(Instant::now()));
    let o = sdp::warm_start(&p, Some(3), &settings(), &ctl).unwrap();
    assert_eq!(o.report.status, "MaxTime");
    assert_eq!(o.report.iterations, 0);
    assert_eq!(o.z, p.prior.mean_vector(), "batches not started keep the prior mean");
    let o = sdp::warm_start(&p, None, &settings(), &ctl).unwrap();
    assert_eq!(o.report.status, "MaxTime");
    assert!(o.z.iter().all(|v| v.is_finite()));
}

#[test]
fn iteration_limit_is_a_status_with_an_iterate() {
    let p = random_problem(93, spec(6, CovarianceKind::Propagated, true, 0.0));
    let s = SdpSettings { max_iter: 3, parallel_batches: false, ..SdpSettings::default() };
    let o = sdp::warm_start(&p, None, &s, &Control::none()).unwrap();
    assert_eq!(o.report.status, "MaxIterations");
    assert_eq!(o.report.iterations, 3);
    assert_eq!(o.z.len(), p.n_decision());
    assert!(o.z.iter().all(|v| v.is_finite()));
}

#[test]
fn bad_settings_are_typed_errors_naming_the_field() {
    let p = random_problem(94, spec(3, CovarianceKind::Independent, false, 0.0));
    let field = |r: Result<sdp::SdpOutcome, EstimatorError>| match r {
        Err(EstimatorError::Settings(e)) => e.field,
        other => panic!("expected a settings error, got {other:?}"),
    };
    assert_eq!(field(sdp::warm_start(&p, Some(0), &settings(), &Control::none())), "warm_start.batch_size");
    let s = SdpSettings { tol_feas: -1.0, ..settings() };
    assert_eq!(field(sdp::warm_start(&p, None, &s, &Control::none())), "sdp.tol_feas");
    let s = SdpSettings { max_iter: 0, ..settings() };
    assert_eq!(field(sdp::warm_start(&p, None, &s, &Control::none())), "sdp.max_iter");
}

#[test]
fn invalid_problem_is_a_typed_error() {
    let mut p = random_problem(95, spec(3, CovarianceKind::Independent, false, 0.0));
    if let StateCovariance::Independent { blocks } = &mut p.state_covariance {
        *blocks = estimator::PerStep::Constant(Mat::from_fn(3, 3, |i, j| if i == j { -1.0 } else { 0.0 }));
    }
    match sdp::warm_start(&p, None, &settings(), &Control::none()) {
        Err(EstimatorError::Problem(e)) => assert!(e.field().starts_with("state_covariance"), "{e}"),
        other => panic!("expected a problem error, got {other:?}"),
    }
}
