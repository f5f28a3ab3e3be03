//! The GD stage (L-BFGS and Newton), the Laplace posterior and the noise-scale choice.

use std::sync::Mutex;
use std::time::Instant;

use estimator::cost::{dense, CostModel};
use estimator::gd::minimize;
use estimator::posterior::{laplace, smoothed_states};
use estimator::testing::{random_problem, synthetic_example, CovarianceKind, PriorKind, RandomProblemSpec};
use estimator::{CancelToken, Control, EstimatorError, GdMethod, GdSettings, ProgressEvent, StopReason};

fn prior_start(p: &estimator::Problem) -> Vec<f64> {
    let mut z = p.prior.mean_vector();
    z.resize(p.n_decision(), 0.0);
    z
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1.0)
}

#[test]
fn gd_never_ends_above_warm_start_and_reduces_gradient() {
    let mut s = 0;
    for covariance in [CovarianceKind::Independent, CovarianceKind::Propagated, CovarianceKind::Dense] {
        for prior in [PriorKind::RandomWalk, PriorKind::Dense] {
            for bias in [false, true] {
                s += 1;
                let spec = RandomProblemSpec { n_t: 6, n_x: 3, n_y: 2, covariance, prior, bias, missing_fraction: 0.2 };
                let p = random_problem(40 + s, spec);
                let z0 = prior_start(&p);
                let model = CostModel::new(&p).unwrap();
                let j0 = model.cost(&z0).unwrap();
                for method in [GdMethod::Auto, GdMethod::Lbfgs] {
                    let settings = GdSettings { method, ..Default::default() };
                    let out = minimize(&p, z0.clone(), &settings, &Control::none()).unwrap();
                    assert!(out.cost <= j0, "{spec:?}: {} > {j0}", out.cost);
                    assert_eq!(out.cost_start, j0);
                    assert_eq!(out.cost, model.cost(&out.z).unwrap());
                    assert!(
                        matches!(out.stop_reason, StopReason::GradientTolerance | StopReason::CostTolerance),
                        "{spec:?} {method:?}: {:?} after {} iterations, |g| {}",
                        out.stop_reason,
                        out.iterations,
                        out.gradient_norm
                    );
                    assert!(out.gradient_norm <= 1e-5 * out.cost.abs().max(1.0), "{spec:?} {method:?}: |g| {}", out.gradient_norm);
                }
            }
        }
    }
}

#[test]
fn lbfgs_and_newton_reach_the_same_cost() {
    for (s, bias) in [false, true].into_iter().enumerate() {
        let spec = RandomProblemSpec {
            n_t: 30,
            n_x: 3,
            n_y: 2,
            covariance: CovarianceKind::Independent,
            prior: PriorKind::RandomWalk,
            bias,
            missing_fraction: 0.1,
        };
        let p = random_problem(77 + s as u64, spec);
        let z0 = prior_start(&p);
        let tight = GdSettings { grad_tol: 1e-10, cost_rel_tol: 0.0, ..Default::default() };
        let newton = minimize(&p, z0.clone(), &GdSettings { method: GdMethod::Newton, ..tight.clone() }, &Control::none()).unwrap();
        let lbfgs = minimize(&p, z0, &GdSettings { method: GdMethod::Lbfgs, ..tight }, &Control::none()).unwrap();
        assert_eq!(newton.method, "newton");
        assert_eq!(lbfgs.method, "lbfgs");
        assert!(rel(newton.cost, lbfgs.cost) < 1e-8, "bias {bias}: newton {} vs lbfgs {}", newton.cost, lbfgs.cost);
        assert!(newton.iterations < lbfgs.iterations, "Newton {} iterations, L-BFGS {}", newton.iterations, lbfgs.iterations);
    }
}

#[test]
fn stop_reasons() {
    let spec = RandomProblemSpec { n_t: 10, n_x: 3, n_y: 1, ..Default::default() };
    let p = random_problem(5, spec);
    let z0 = prior_start(&p);
    for method in [GdMethod::Newton, GdMethod::Lbfgs] {
        let one = GdSettings { method, max_iter: 1, ..Default::default() };
        let out = minimize(&p, z0.clone(), &one, &Control::none()).unwrap();
        assert_eq!(out.stop_reason, StopReason::MaxIterations, "{method:?}");
        assert_eq!(out.iterations, 1);
        // One L-BFGS iteration always decreases J; one Levenberg–Marquardt trial may be rejected.
        assert!(out.cost <= out.cost_start);
        if method == GdMethod::Lbfgs {
            assert!(out.cost < out.cost_start);
        }

        let token = CancelToken::new();
        token.cancel();
        let ctl = Control::new(&|_: &ProgressEvent| {}, token, None);
        let err = minimize(&p, z0.clone(), &GdSettings { method, ..Default::default() }, &ctl).unwrap_err();
        assert_eq!(err, EstimatorError::Cancelled);

        let ctl = Control::new(&|_: &ProgressEvent| {}, CancelToken::new(), Some(Instant::now()));
        let out = minimize(&p, z0.clone(), &GdSettings { method, ..Default::default() }, &ctl).unwrap();
        assert_eq!(out.stop_reason, StopReason::TimeLimit);
        assert!(out.cost <= out.cost_start);
    }
}

#[test]
fn progress_is_reported_every_iteration() {
    let spec = RandomProblemSpec { n_t: 10, n_x: 3, n_y: 1, ..Default::default() };
    let p = random_problem(6, spec);
    let events = Mutex::new(Vec::new());
    let cb = |e: &ProgressEvent| events.lock().unwrap().push(e.clone());
    let ctl = Control::new(&cb, CancelToken::new(), None);
    let out = minimize(&p, prior_start(&p), &GdSettings { method: GdMethod::Lbfgs, ..Default::default() }, &ctl).unwrap();
    let ev = events.into_inner().unwrap();
    assert_eq!(ev.len(), out.iterations);
    assert!(ev.iter().all(|e| e.stage == estimator::Stage::Gd));
    assert!(ev.windows(2).all(|w| w[1].cost <= w[0].cost && w[1].iteration == w[0].iteration + 1));
    assert_eq!(ev.last().unwrap().cost, out.cost);
}

#[test]
fn bad_warm_start_is_a_typed_error() {
    let spec = RandomProblemSpec::default();
    let p = random_problem(8, spec);
    let mut z0 = prior_start(&p);
    z0[2] = f64::NAN;
    match minimize(&p, z0, &GdSettings::default(), &Control::none()) {
        Err(EstimatorError::Numerical { stage, reason }) => {
            assert_eq!(stage, "gd");
            assert!(reason.contains("warm start"), "{reason}");
        }
        other => panic!("expected a numerical error, got {other:?}"),
    }
    let short = vec![0.0; 3];
    assert!(matches!(minimize(&p, short, &GdSettings::default(), &Control::none()), Err(EstimatorError::Numerical { .. })));
}

#[test]
fn deterministic_bit_for_bit() {
    for covariance in [CovarianceKind::Independent, CovarianceKind::Propagated] {
        let spec = RandomProblemSpec { n_t: 12, n_x: 3, n_y: 2, covariance, bias: true, ..Default::default() };
        let p = random_problem(9, spec);
        let a = minimize(&p, prior_start(&p), &GdSettings::default(), &Control::none()).unwrap();
        let b = minimize(&p, prior_start(&p), &GdSettings::default(), &Control::none()).unwrap();
        assert_eq!(a.iterations, b.iterations);
        assert!(a.z.iter().zip(&b.z).all(|(x, y)| x.to_bits() == y.to_bits()));
        assert_eq!(a.cost.to_bits(), b.cost.to_bits());
    }
}

#[test]
fn synthetic_example_estimate_is_closer_to_truth_than_prior_mean() {
    for seed in [2024, 7, 123] {
        let (p, truth) = synthetic_example(seed, 100);
        let z0 = prior_start(&p);
        let out = minimize(&p, z0.clone(), &GdSettings::default(), &Control::none()).unwrap();
        let rmse = |z: &[f64]| (z.iter().zip(&truth).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / truth.len() as f64).sqrt();
        let (r_gd, r_prior) = (rmse(&out.z), rmse(&z0));
        println!("seed {seed}: RMSE(θ) GD {r_gd:.4}, prior mean {r_prior:.4}, J {} -> {}", out.cost_start, out.cost);
        assert!(r_gd < r_prior, "seed {seed}: GD RMSE {r_gd} vs prior-mean RMSE {r_prior}");
        assert!(out.cost < out.cost_start);
    }
}

// ---------------------------------------------------------------------------------------------
// Posterior.

#[test]
fn smoothed_states_agree_between_structured_and_dense() {
    for covariance in [CovarianceKind::Independent, CovarianceKind::Propagated] {
        let spec = RandomProblemSpec { n_t: 6, n_x: 3, n_y: 2, covariance, bias: true, missing_fraction: 0.3, ..Default::default() };
        let p = random_problem(31, spec);
        let mut z = prior_start(&p);
        z[p.n_t() * p.n_theta()] = 0.3;
        let (m, c) = smoothed_states(&p, &z).unwrap();
        // Same problem with the covariance given densely: the dense conditional.
        let mut pd = p.clone();
        pd.state_covariance = estimator::StateCovariance::Dense(dense::state_covariance_dense(&p));
        let (md, cd) = smoothed_states(&pd, &z).unwrap();
        for k in 0..p.n_t() {
            for i in 0..p.n_x() {
                assert!((m[(k, i)] - md[(k, i)]).abs() < 1e-9, "{covariance:?} mean k={k}");
                for j in 0..p.n_x() {
                    assert!((c[k][(i, j)] - cd[k][(i, j)]).abs() < 1e-9, "{covariance:?} cov k={k}");
                }
            }
        }
    }
}

#[test]
fn laplace_matches_exact_gaussian_posterior_when_cost_is_quadratic() {
    // Σ_x tiny: Σ_y ≈ Σ_v does not depend on θ, so J is (nearly) quadratic in θ and the exact
    // posterior of θ is Gaussian with covariance (Σ_θ⁻¹ + Xᵀ Σ_v⁻¹ X)⁻¹, X = ∂(C(θ)x̄)/∂θ.
    use faer::Mat;
    for (s, prior) in [PriorKind::RandomWalk, PriorKind::Dense].into_iter().enumerate() {
        let spec = RandomProblemSpec { n_t: 5, n_x: 2, n_y: 1, prior, ..Default::default() };
        let mut p = random_problem(50 + s as u64, spec);
        let n_t = p.n_t();
        let n_x = p.n_x();
        p.state_covariance = estimator::StateCovariance::Independent {
            blocks: estimator::PerStep::Constant(Mat::from_fn(n_x, n_x, |i, j| if i == j { 1e-10 } else { 0.0 })),
        };
        let out = minimize(&p, prior_start(&p), &GdSettings::default(), &Control::none()).unwrap();
        let post = laplace(&p, &out.z).unwrap();
        let (_, sigma_theta) = dense::prior_dense(&p);
        let n = n_t * n_x;
        let prior_inv = sigma_theta.llt(faer::Side::Lower).unwrap();
        let mut info = faer::linalg::solvers::DenseSolveCore::inverse(&prior_inv);
        let sv = dense::measurement_noise_dense(&p);
        for k in 0..n_t {
            let w = 1.0 / sv[(k, k)];
            for a in 0..n_x {
                for b in 0..n_x {
                    info[(k * n_x + a, k * n_x + b)] += w * p.nominal_state[(k, a)] * p.nominal_state[(k, b)];
                }
            }
        }
        let cov = faer::linalg::solvers::DenseSolveCore::inverse(&info.llt(faer::Side::Lower).unwrap());
        for r in 0..n {
            let exact = cov[(r, r)].sqrt();
            let got = post.theta_std[(r / n_x, r % n_x)];
            assert!(rel(got, exact) < 1e-5, "{prior:?} θ[{r}]: Laplace std {got} vs exact {exact}");
        }
    }
}

#[test]
fn block_marginals_equal_dense_inverse_blocks() {
    for (s, bias) in [false, true].into_iter().enumerate() {
        let spec = RandomProblemSpec { n_t: 7, n_x: 2, n_y: 2, bias, missing_fraction: 0.2, ..Default::default() };
        let p = random_problem(60 + s as u64, spec);
        let model = CostModel::new(&p).unwrap();
        let out = minimize(&p, prior_start(&p), &GdSettings::default(), &Control::none()).unwrap();
        let h = model.block_hessian(&out.z).unwrap();
        let n = h.dim();
        let dense_h = h.to_dense();
        let hm = faer::Mat::from_fn(n, n, |i, j| dense_h[i * n + j]);
        let inv = faer::linalg::solvers::DenseSolveCore::inverse(&hm.llt(faer::Side::Lower).unwrap());
        let fac = h.factor(0.0).unwrap();
        let (diag, cross, corner) = fac.marginal_blocks();
        let (nb, ne) = (h.nb, h.ne);
        for k in 0..h.n_t {
            for i in 0..nb {
                for j in 0..nb {
                    let d = inv[(k * nb + i, k * nb + j)];
                    assert!((diag[k * nb * nb + i * nb + j] - d).abs() < 1e-10 * d.abs().max(1e-3), "block {k} ({i},{j})");
                }
                for c in 0..ne {
                    let d = inv[(k * nb + i, h.n_t * nb + c)];
                    assert!((cross[(k * nb + i) * ne + c] - d).abs() < 1e-10 * d.abs().max(1e-3));
                }
            }
        }
        for a in 0..ne {
            for b in 0..ne {
                let d = inv[(h.n_t * nb + a, h.n_t * nb + b)];
                assert!((corner[a * ne + b] - d).abs() < 1e-10 * d.abs().max(1e-3));
            }
        }
        // The Laplace posterior uses these blocks: θ std = sqrt(2 (H⁻¹)_ii).
        let post = laplace(&p, &out.z).unwrap();
        for k in 0..h.n_t {
            for i in 0..nb {
                let expect = (2.0 * inv[(k * nb + i, k * nb + i)]).sqrt();
                assert!(rel(post.theta_std[(k, i)], expect) < 1e-9);
            }
        }
        // log det agrees with the dense determinant.
        let l = hm.llt(faer::Side::Lower).unwrap();
        let ld: f64 = (0..n).map(|i| 2.0 * l.L()[(i, i)].ln()).sum();
        assert!(rel(fac.logdet(), ld) < 1e-10);
    }
}

#[test]
fn dense_laplace_path_agrees_with_block_path() {
    // The same problem through the dense (finite-difference Hessian) path: give Σ_x densely.
    let spec = RandomProblemSpec { n_t: 5, n_x: 2, n_y: 1, bias: true, ..Default::default() };
    let p = random_problem(70, spec);
    let out = minimize(&p, prior_start(&p), &GdSettings { grad_tol: 1e-11, ..Default::default() }, &Control::none()).unwrap();
    let a = laplace(&p, &out.z).unwrap();
    let mut pd = p.clone();
    pd.state_covariance = estimator::StateCovariance::Dense(dense::state_covariance_dense(&p));
    let b = laplace(&pd, &out.z).unwrap();
    for k in 0..p.n_t() {
        for i in 0..p.n_theta() {
            assert!(rel(a.theta_std[(k, i)], b.theta_std[(k, i)]) < 1e-5, "θ std ({k},{i})");
        }
        assert!(rel(a.predicted_std[(k, 0)], b.predicted_std[(k, 0)]) < 1e-5);
        assert!(rel(a.smoothed_std[(k, 0)], b.smoothed_std[(k, 0)]) < 1e-5);
        assert!(a.smoothed_std[(k, 0)] >= 0.0 && a.predicted_std[(k, 0)] > 0.0);
    }
}

// ---------------------------------------------------------------------------------------------
// Noise scales.

#[test]
fn laplace_evidence_is_exact_for_a_linear_gaussian_model() {
    // Σ_x tiny: y = X θ + v with θ ~ N(μ, Σ_θ), so p(y) = N(X μ, X Σ_θ Xᵀ + Σ_v) exactly and the
    // Laplace approximation (exact for a quadratic J) must reproduce −2 log p(y).
    use faer::Mat;
    let spec = RandomProblemSpec { n_t: 6, n_x: 2, n_y: 1, ..Default::default() };
    let mut p = random_problem(90, spec);
    let (n_t, n_x) = (p.n_t(), p.n_x());
    p.state_covariance = estimator::StateCovariance::Independent {
        blocks: estimator::PerStep::Constant(Mat::from_fn(n_x, n_x, |i, j| if i == j { 1e-12 } else { 0.0 })),
    };
    let settings = estimator::SolveSettings { gd: GdSettings { grad_tol: 1e-12, ..Default::default() }, ..Default::default() };
    let (value, _) = estimator::noise_scale::neg2_log_evidence(&p, prior_start(&p), &settings, &Control::none()).unwrap();
    let (mu, sigma_theta) = dense::prior_dense(&p);
    let x = Mat::from_fn(n_t, n_t * n_x, |k, c| if c / n_x == k { p.nominal_state[(k, c % n_x)] } else { 0.0 });
    let cov = &x * &sigma_theta * x.transpose() + dense::measurement_noise_dense(&p);
    let mean = &x * Mat::from_fn(n_t * n_x, 1, |i, _| mu[i]);
    let r = Mat::from_fn(n_t, 1, |k, _| p.measurements[(k, 0)] - mean[(k, 0)]);
    let llt = cov.llt(faer::Side::Lower).unwrap();
    let w = faer::linalg::solvers::Solve::solve(&llt, &r);
    let quad: f64 = (0..n_t).map(|k| r[(k, 0)] * w[(k, 0)]).sum();
    let ld: f64 = (0..n_t).map(|k| 2.0 * llt.L()[(k, k)].ln()).sum();
    let exact = n_t as f64 * (2.0 * std::f64::consts::PI).ln() + ld + quad;
    assert!((value - exact).abs() < 1e-6 * exact.abs().max(1.0), "Laplace {value} vs exact {exact}");
}

#[test]
fn noise_scale_recovers_a_misstated_measurement_noise() {
    // Data simulated with σ_v² = 0.04 while the problem states Σ_v = 1: the evidence should
    // pick a measurement factor near 0.04, and a higher evidence than the stated scales.
    use faer::Mat;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let (n_t, n_x) = (200usize, 2usize);
    let mut nrm = || -> f64 { StandardNormal.sample(&mut rng) };
    let xbar = Mat::from_fn(n_t, n_x, |k, j| if j == 0 { 1.0 } else { (k as f64 * 0.1).sin() * 2.0 });
    let mut c = [1.0, 0.5];
    let mut y = Mat::zeros(n_t, 1);
    for k in 0..n_t {
        for v in c.iter_mut() {
            *v += 0.02 * nrm();
        }
        let x: Vec<f64> = (0..n_x).map(|j| xbar[(k, j)] + 0.1 * nrm()).collect();
        y[(k, 0)] = c[0] * x[0] + c[1] * x[1] + 0.2 * nrm();
    }
    let eye = |n: usize, s: f64| Mat::from_fn(n, n, |i, j| if i == j { s } else { 0.0 });
    let p = estimator::Problem::new(
        xbar,
        y,
        estimator::MeasurementNoise::Blocks(estimator::PerStep::Constant(eye(1, 1.0))),
        estimator::StateCovariance::Independent { blocks: estimator::PerStep::Constant(eye(n_x, 0.01)) },
        estimator::Prior::random_walk(n_t, &[1.0, 0.5], &[0.0, 0.0], eye(2, 1.0), eye(2, 0.02 * 0.02)),
        false,
        Default::default(),
    )
    .unwrap();
    let settings = estimator::SolveSettings::default();
    let (scaled, ns) = estimator::noise_scale::choose(&p, &settings, &Control::none()).unwrap();
    println!("chosen: {ns:?}");
    assert!(ns.measurement_factor > 0.01 && ns.measurement_factor < 0.16, "{ns:?}");
    let (v_given, _) = estimator::noise_scale::neg2_log_evidence(&p, prior_start(&p), &settings, &Control::none()).unwrap();
    assert!(ns.log_evidence > -0.5 * v_given, "{} vs {}", ns.log_evidence, -0.5 * v_given);
    let estimator::MeasurementNoise::Blocks(b) = &scaled.measurement_noise else { panic!() };
    assert!((b.at(0)[(0, 0)] - ns.measurement_factor).abs() < 1e-15);
    // Cancellation is honoured.
    let token = CancelToken::new();
    token.cancel();
    let ctl = Control::new(&|_: &ProgressEvent| {}, token, None);
    assert_eq!(estimator::noise_scale::choose(&p, &settings, &ctl).unwrap_err(), EstimatorError::Cancelled);
}

#[test]
fn pipeline_with_prior_mean_warm_start_gives_error_bars() {
    // End to end through `solve` (GD, smoothed reconstruction, Laplace), both noise modes.
    let p = estimator::testing::depth_like_problem(4, 300);
    for noise_scale in [estimator::NoiseScaleMode::AsGiven, estimator::NoiseScaleMode::Evidence] {
        let settings = estimator::SolveSettings {
            warm_start: estimator::settings::WarmStart::PriorMean,
            noise_scale: noise_scale.clone(),
            ..Default::default()
        };
        let sol = estimator::solve(&p, &settings, &Control::none(), &|_| {}).unwrap();
        let part = &sol.parts[0];
        assert_eq!(part.evaluator, estimator::Evaluator::Independent);
        assert!(part.cost <= part.cost_warm_start);
        assert!(part.posterior_note.is_none(), "{:?}", part.posterior_note);
        let std = sol.predicted_std.as_ref().unwrap();
        let sstd = sol.smoothed_std.as_ref().unwrap();
        for k in 0..p.n_t() {
            assert!(std[(k, 0)] > 0.0 && std[(k, 0)].is_finite());
            assert!(sstd[(k, 0)] > 0.0 && sstd[(k, 0)].is_finite());
        }
        // Σ_x,k = 10⁻³ I with C ≈ 20 puts C Σ_x Cᵀ ≈ 0.4 far above Σ_v = 10⁻⁴: the nominal
        // reconstruction C_k x̄_k may miss the data (the thesis' effect, method note §8), while
        // the smoothed one C_k E[x_k|y] must fit it closely.
        let rms = |m: &faer::Mat<f64>| ((0..p.n_t()).map(|k| (m[(k, 0)] - p.measurements[(k, 0)]).powi(2)).sum::<f64>() / p.n_t() as f64).sqrt();
        let (r_pred, r_smooth) = (rms(&sol.predicted), rms(&sol.smoothed));
        println!("{noise_scale:?}: rms misfit predicted {r_pred:.4}, smoothed {r_smooth:.4}, scales {:?}", part.noise_scale);
        assert!(r_smooth < 0.02 && r_smooth <= r_pred, "{noise_scale:?}: {r_smooth} vs {r_pred}");
        assert!(r_pred < 0.5, "{noise_scale:?}: {r_pred}");
        if noise_scale == estimator::NoiseScaleMode::Evidence {
            // The chosen scales make the nominal reconstruction fit (true noise 0.01).
            assert!(r_pred < 0.03, "evidence scales: predicted misfit {r_pred}");
        }
        assert_eq!(part.noise_scale.is_some(), noise_scale == estimator::NoiseScaleMode::Evidence);
    }
}
