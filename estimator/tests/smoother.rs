//! The dual Kalman smoother against an independent dense oracle: the exact Gaussian posterior
//! mean of the same linear model, built from scratch here in information form (dense Σ_θ from the
//! prior's definition, dense 𝒜 Σ_wx 𝒜ᵀ for the propagated state covariance, dense H).
#![allow(non_snake_case)]

use estimator::EstimatorError;
use estimator::control::{CancelToken, Control};
use estimator::problem::{PerStep, Prior, Problem, StateCovariance};
use estimator::smoother::{bias_prior_std, dual_kalman_smoother, marginal_state_covariances, output_noise_covariances};
use estimator::testing::{CovarianceKind, PriorKind, RandomProblemSpec, random_problem};
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

fn inverse(m: &Mat<f64>) -> Mat<f64> {
    let n = m.nrows();
    m.llt(Side::Lower).expect("SPD").solve(Mat::<f64>::identity(n, n))
}

/// Dense Σ_θ (time-major) of the problem's prior, from its definition.
fn dense_prior(p: &Problem) -> (Vec<f64>, Mat<f64>) {
    let (n_t, n_th) = (p.n_t(), p.n_theta());
    match &p.prior {
        Prior::Dense { mean, cov } => (mean.clone(), cov.clone()),
        Prior::RandomWalk { initial_cov, step_cov, .. } => {
            // Cov[θ_k, θ_l] = Σ_θ0 + Σ_{m < min(k,l)} Σ_η,m.
            let mut cum = vec![initial_cov.clone()];
            for k in 1..n_t {
                cum.push(&cum[k - 1] + step_cov.at(k - 1));
            }
            let cov = Mat::from_fn(n_t * n_th, n_t * n_th, |a, b| cum[(a / n_th).min(b / n_th)][(a % n_th, b % n_th)]);
            (p.prior.mean_vector(), cov)
        }
    }
}

/// Dense Σ_x = 𝒜 Σ_wx 𝒜ᵀ (or the given blocks) and its diagonal blocks.
fn state_blocks(p: &Problem) -> Vec<Mat<f64>> {
    let (n_t, n_x) = (p.n_t(), p.n_x());
    match &p.state_covariance {
        StateCovariance::Independent { blocks } => (0..n_t).map(|k| blocks.at(k).clone()).collect(),
        StateCovariance::Dense(m) => {
            (0..n_t).map(|k| Mat::from_fn(n_x, n_x, |i, j| m[(k * n_x + i, k * n_x + j)])).collect()
        }
        StateCovariance::Propagated { transition, initial, process_noise } => {
            let n = n_t * n_x;
            // 𝒜 block (k, m) = A_{k−1} ⋯ A_m (identity for m = k), zero above the diagonal.
            let mut big_a = Mat::<f64>::zeros(n, n);
            for m in 0..n_t {
                let mut blk = Mat::<f64>::identity(n_x, n_x);
                for k in m..n_t {
                    if k > m {
                        blk = transition.at(k - 1) * &blk;
                    }
                    for i in 0..n_x {
                        for j in 0..n_x {
                            big_a[(k * n_x + i, m * n_x + j)] = blk[(i, j)];
                        }
                    }
                }
            }
            let mut wx = Mat::<f64>::zeros(n, n);
            for k in 0..n_t {
                let b = if k == 0 { initial.clone() } else { process_noise.at(k - 1).clone() };
                for i in 0..n_x {
                    for j in 0..n_x {
                        wx[(k * n_x + i, k * n_x + j)] = b[(i, j)];
                    }
                }
            }
            let sx = &big_a * &wx * big_a.transpose();
            (0..n_t).map(|k| Mat::from_fn(n_x, n_x, |i, j| sx[(k * n_x + i, k * n_x + j)])).collect()
        }
    }
}

/// The exact posterior mean of z = [θ; b] under y_k = H_k θ_k + b + ε_k, ε_k ~ N(0, R_k), in
/// information form: (Σ⁻¹ + Hᵀ R⁻¹ H) z = Σ⁻¹ μ + Hᵀ R⁻¹ y.
fn oracle(p: &Problem) -> Vec<f64> {
    let (n_t, n_x, n_y, n_th) = (p.n_t(), p.n_x(), p.n_y(), p.n_theta());
    let n_b = if p.estimate_bias { n_y } else { 0 };
    let n = n_t * n_th + n_b;
    let (mu, cov) = dense_prior(p);
    let px = state_blocks(p);
    let r: Vec<Mat<f64>> = (0..n_t)
        .map(|k| {
            let c = Mat::from_fn(n_y, n_x, |i, j| mu[k * n_th + i * n_x + j]);
            &c * &px[k] * c.transpose() + p.measurement_noise.block(k, n_y)
        })
        .collect();
    let obs: Vec<(usize, usize)> = (0..n_t)
        .flat_map(|k| (0..n_y).map(move |i| (k, i)))
        .filter(|&(k, i)| p.measurements[(k, i)].is_finite())
        .collect();
    let n_o = obs.len();
    let h = Mat::from_fn(n_o, n, |row, a| {
        let (k, i) = obs[row];
        if a >= n_t * n_th {
            return if a - n_t * n_th == i { 1.0 } else { 0.0 };
        }
        let (ka, rest) = (a / n_th, a % n_th);
        if ka == k && rest / n_x == i { p.nominal_state[(k, rest % n_x)] } else { 0.0 }
    });
    let r_o = Mat::from_fn(n_o, n_o, |a, b| if obs[a].0 == obs[b].0 { r[obs[a].0][(obs[a].1, obs[b].1)] } else { 0.0 });
    let r_inv = inverse(&r_o);
    let cov_inv = inverse(&cov);
    let sb2 = bias_prior_std(p).powi(2);
    let mut prior_prec = Mat::<f64>::zeros(n, n);
    for a in 0..n_t * n_th {
        for b in 0..n_t * n_th {
            prior_prec[(a, b)] = cov_inv[(a, b)];
        }
    }
    for i in 0..n_b {
        prior_prec[(n_t * n_th + i, n_t * n_th + i)] = 1.0 / sb2;
    }
    let y = Mat::from_fn(n_o, 1, |a, _| p.measurements[obs[a]]);
    let mut mu_aug = Mat::<f64>::zeros(n, 1);
    for a in 0..n_t * n_th {
        mu_aug[(a, 0)] = mu[a];
    }
    let lam = &prior_prec + h.transpose() * &r_inv * &h;
    let rhs = &prior_prec * &mu_aug + h.transpose() * &r_inv * &y;
    let z = lam.llt(Side::Lower).expect("posterior precision SPD").solve(&rhs);
    (0..n).map(|a| z[(a, 0)]).collect()
}

fn max_rel_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    a.iter().zip(b).fold(0.0f64, |m, (x, y)| m.max((x - y).abs())) / scale
}

#[test]
fn smoother_equals_dense_posterior_mean_on_random_problems() {
    let mut cases = 0;
    for seed in 0..3u64 {
        for covariance in [CovarianceKind::Independent, CovarianceKind::Propagated, CovarianceKind::Dense] {
            for prior in [PriorKind::RandomWalk, PriorKind::Dense] {
                for bias in [false, true] {
                    for missing_fraction in [0.0, 0.3] {
                        let spec = RandomProblemSpec {
                            n_t: 4 + seed as usize * 3,
                            n_x: 2 + (seed as usize % 2),
                            n_y: 1 + (seed as usize % 3),
                            covariance,
                            prior,
                            bias,
                            missing_fraction,
                        };
                        let p = random_problem(1000 + seed, spec);
                        let z = dual_kalman_smoother(&p, &Control::none()).unwrap();
                        assert_eq!(z.len(), p.n_decision());
                        let want = oracle(&p);
                        let d = max_rel_diff(&z, &want);
                        assert!(d < 1e-9, "seed {seed} {spec:?}: max relative difference {d:e}");
                        cases += 1;
                    }
                }
            }
        }
    }
    assert_eq!(cases, 72);
}

/// A horizon spanning several cancellation-check batches, with gaps, bias and the propagated model.
#[test]
fn long_horizon_matches_oracle() {
    let spec = RandomProblemSpec {
        n_t: 150,
        n_x: 2,
        n_y: 2,
        covariance: CovarianceKind::Propagated,
        prior: PriorKind::RandomWalk,
        bias: true,
        missing_fraction: 0.2,
    };
    let p = random_problem(77, spec);
    let z = dual_kalman_smoother(&p, &Control::none()).unwrap();
    let d = max_rel_diff(&z, &oracle(&p));
    assert!(d < 1e-9, "max relative difference {d:e}");
}

/// The structured (RTS) path and the dense-prior path agree when the dense prior is the random
/// walk's own covariance.
#[test]
fn random_walk_and_equivalent_dense_prior_agree() {
    for (seed, bias) in [(5u64, false), (6, true)] {
        let spec = RandomProblemSpec { n_t: 9, n_x: 3, n_y: 2, bias, missing_fraction: 0.25, ..Default::default() };
        let p = random_problem(seed, spec);
        let (mean, cov) = dense_prior(&p);
        let mut q = p.clone();
        q.prior = Prior::Dense { mean, cov };
        q.validate().unwrap();
        let a = dual_kalman_smoother(&p, &Control::none()).unwrap();
        let b = dual_kalman_smoother(&q, &Control::none()).unwrap();
        let d = max_rel_diff(&a, &b);
        assert!(d < 1e-9, "seed {seed}: {d:e}");
    }
}

/// The helper covariances match the dense definitions (P_k the diagonal blocks of 𝒜 Σ_wx 𝒜ᵀ).
#[test]
fn marginal_covariances_match_dense_definition() {
    for covariance in [CovarianceKind::Independent, CovarianceKind::Propagated, CovarianceKind::Dense] {
        let p = random_problem(3, RandomProblemSpec { n_t: 6, covariance, ..Default::default() });
        let got = marginal_state_covariances(&p);
        let want = state_blocks(&p);
        for k in 0..p.n_t() {
            for i in 0..p.n_x() {
                for j in 0..p.n_x() {
                    assert!((got[k][(i, j)] - want[k][(i, j)]).abs() < 1e-12, "{covariance:?} k={k}");
                }
            }
        }
        assert_eq!(output_noise_covariances(&p).len(), p.n_t());
    }
}

/// An output that is never observed carries no information about its bias: b_i stays at the
/// prior mean 0, while the observed output's bias is estimated.
#[test]
fn unobserved_output_keeps_zero_bias() {
    let mut p = random_problem(11, RandomProblemSpec { n_t: 12, n_x: 2, n_y: 2, bias: true, ..Default::default() });
    for k in 0..p.n_t() {
        p.measurements[(k, 1)] = f64::NAN;
    }
    let z = dual_kalman_smoother(&p, &Control::none()).unwrap();
    let nb = z.len();
    assert!(z[nb - 1].abs() < 1e-12, "b_1 = {}", z[nb - 1]);
    assert!(z[nb - 2].abs() > 1e-6, "b_0 = {}", z[nb - 2]);
    let d = max_rel_diff(&z, &oracle(&p));
    assert!(d < 1e-9, "{d:e}");
}

#[test]
fn single_step_and_cancellation() {
    let p = random_problem(2, RandomProblemSpec { n_t: 1, bias: true, ..Default::default() });
    let z = dual_kalman_smoother(&p, &Control::none()).unwrap();
    assert!(max_rel_diff(&z, &oracle(&p)) < 1e-9);

    let p = random_problem(2, RandomProblemSpec { n_t: 200, n_x: 1, n_y: 1, ..Default::default() });
    let token = CancelToken::new();
    token.cancel();
    let ctl = Control { cancel: token, ..Control::none() };
    assert_eq!(dual_kalman_smoother(&p, &ctl), Err(EstimatorError::Cancelled));
}

/// A constant random walk step covariance (PerStep::Constant) works like the varying one.
#[test]
fn constant_step_covariance() {
    let p = random_problem(21, RandomProblemSpec { n_t: 10, ..Default::default() });
    let mut q = p.clone();
    if let Prior::RandomWalk { step_cov, .. } = &mut q.prior {
        let first = step_cov.at(0).clone();
        *step_cov = PerStep::Constant(first);
    }
    q.validate().unwrap();
    let z = dual_kalman_smoother(&q, &Control::none()).unwrap();
    assert!(max_rel_diff(&z, &oracle(&q)) < 1e-9);
}


/// As a warm start on the authors' synthetic example: the pipeline reports it, J at the smoother
/// point is what the cost model gives there, and the smoother point is closer to the true output
/// maps than the prior mean it starts from.
#[test]
fn warm_start_on_the_synthetic_example() {
    use estimator::cost::CostModel;
    use estimator::settings::{SolveSettings, WarmStart};
    let (p, truth) = estimator::testing::synthetic_example(7, 40);
    let z = dual_kalman_smoother(&p, &Control::none()).unwrap();
    let prior = p.prior.mean_vector();
    let rms = |v: &[f64]| (v.iter().zip(&truth).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / truth.len() as f64).sqrt();
    let (e_smoother, e_prior) = (rms(&z), rms(&prior));
    eprintln!("θ RMS error: smoother {e_smoother:.4}, prior mean {e_prior:.4}");
    assert!(e_smoother < e_prior, "smoother {e_smoother} vs prior mean {e_prior}");
    let model = CostModel::new(&p).unwrap();
    let j_smoother = model.cost(&z).expect("Σ_y PD at the smoother point");
    let settings = SolveSettings { warm_start: WarmStart::Smoother, posterior: false, ..Default::default() };
    let sol = estimator::solve(&p, &settings, &Control::none(), &|_| {}).unwrap();
    assert!(sol.parts.iter().all(|e| e.warm_start == "smoother"));
    // Rows are solved separately: the sum of the row problems' warm-start costs is reported.
    assert!(sol.cost <= sol.cost_warm_start + 1e-9 * sol.cost_warm_start.abs().max(1.0));
    eprintln!(
        "J(smoother, joint) = {j_smoother:.4}; pipeline: warm start {:.4} -> {:.4}",
        sol.cost_warm_start, sol.cost
    );
    // On a single-row problem the pipeline starts exactly at the smoother point.
    let row = p.row(0);
    let z_row = dual_kalman_smoother(&row, &Control::none()).unwrap();
    let j_row = CostModel::new(&row).unwrap().cost(&z_row).unwrap();
    let sol = estimator::solve(&row, &settings, &Control::none(), &|_| {}).unwrap();
    assert!((sol.cost_warm_start - j_row).abs() <= 1e-9 * j_row.abs().max(1.0), "{} vs {j_row}", sol.cost_warm_start);
}
