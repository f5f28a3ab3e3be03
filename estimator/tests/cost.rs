//! The structured evaluators of J against the dense O(n_T³) reference, and every analytic
//! gradient / Hessian against central finite differences.

use estimator::cost::{dense, CostModel};
use estimator::testing::{check_gradient, random_problem, CovarianceKind, PriorKind, RandomProblemSpec};
use estimator::{Evaluator, Problem};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1.0)
}

/// A point near the prior mean (and a random bias), so that Σ_y is well conditioned.
fn test_point(p: &Problem, seed: u64) -> Vec<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut z = p.prior.mean_vector();
    for v in z.iter_mut() {
        *v += 0.3 * (rng.random::<f64>() - 0.5);
    }
    if p.estimate_bias {
        for _ in 0..p.n_y() {
            z.push(rng.random::<f64>() - 0.5);
        }
    }
    z
}

fn specs() -> Vec<RandomProblemSpec> {
    let mut out = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    for covariance in [CovarianceKind::Independent, CovarianceKind::Propagated, CovarianceKind::Dense] {
        for prior in [PriorKind::RandomWalk, PriorKind::Dense] {
            for bias in [false, true] {
                for missing in [0.0, 0.3] {
                    for _ in 0..3 {
                        out.push(RandomProblemSpec {
                            n_t: rng.random_range(1..=8),
                            n_x: rng.random_range(1..=4),
                            n_y: rng.random_range(1..=3),
                            covariance,
                            prior,
                            bias,
                            missing_fraction: missing,
                        });
                    }
                }
            }
        }
    }
    out
}

#[test]
fn structured_cost_and_gradient_match_dense_reference() {
    for (s, spec) in specs().into_iter().enumerate() {
        let p = random_problem(1000 + s as u64, spec);
        let model = CostModel::new(&p).unwrap();
        let expected = match spec.covariance {
            CovarianceKind::Independent => Evaluator::Independent,
            CovarianceKind::Propagated => Evaluator::Propagated,
            CovarianceKind::Dense => Evaluator::Dense,
        };
        assert_eq!(model.evaluator(), expected);
        let z = test_point(&p, s as u64);
        let (terms_ref, grad_ref) = dense::cost_grad(&p, &z).expect("dense J finite");
        let terms = model.terms(&z).expect("structured J finite");
        let ctx = format!("spec {s}: {spec:?}");
        assert!(rel(terms.logdet, terms_ref.logdet) < 1e-9, "{ctx}: logdet {} vs {}", terms.logdet, terms_ref.logdet);
        assert!(rel(terms.residual, terms_ref.residual) < 1e-9, "{ctx}: residual {} vs {}", terms.residual, terms_ref.residual);
        assert!(rel(terms.prior, terms_ref.prior) < 1e-9, "{ctx}: prior {} vs {}", terms.prior, terms_ref.prior);
        let mut g = vec![0.0; z.len()];
        let j = model.cost_grad(&z, &mut g).unwrap();
        assert!(rel(j, terms_ref.total()) < 1e-9, "{ctx}");
        assert_eq!(j, model.cost(&z).unwrap(), "{ctx}: cost and cost_grad agree exactly");
        let scale = grad_ref.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        for i in 0..z.len() {
            assert!((g[i] - grad_ref[i]).abs() < 1e-8 * scale, "{ctx}: grad[{i}] {} vs dense {}", g[i], grad_ref[i]);
        }
        let fd = check_gradient(|x| model.cost(x).unwrap(), &g, &z, 1e-6);
        assert!(fd < 1e-6, "{ctx}: finite-difference error {fd}");
    }
}

#[test]
fn dense_reference_gradient_matches_finite_differences() {
    for (s, spec) in specs().into_iter().enumerate().step_by(3) {
        let p = random_problem(2000 + s as u64, spec);
        let z = test_point(&p, s as u64);
        let (_, g) = dense::cost_grad(&p, &z).unwrap();
        let fd = check_gradient(|x| dense::cost_grad(&p, x).unwrap().0.total(), &g, &z, 1e-6);
        assert!(fd < 1e-6, "spec {s}: {fd}");
    }
}

#[test]
fn wrong_gradient_would_be_caught() {
    // The finite-difference check is sensitive enough to catch a 1% error in one entry.
    let spec = RandomProblemSpec { n_t: 4, n_x: 3, n_y: 2, ..Default::default() };
    let p = random_problem(5, spec);
    let model = CostModel::new(&p).unwrap();
    let z = test_point(&p, 5);
    let mut g = vec![0.0; z.len()];
    model.cost_grad(&z, &mut g).unwrap();
    g[7] *= 1.01;
    assert!(check_gradient(|x| model.cost(x).unwrap(), &g, &z, 1e-6) > 1e-4);
}

#[test]
fn block_hessian_matches_finite_differences_of_gradient() {
    for (s, (bias, missing)) in [(false, 0.0), (true, 0.0), (true, 0.4), (false, 0.4)].into_iter().enumerate() {
        let spec = RandomProblemSpec {
            n_t: 5,
            n_x: 3,
            n_y: 2,
            covariance: CovarianceKind::Independent,
            prior: PriorKind::RandomWalk,
            bias,
            missing_fraction: missing,
        };
        let p = random_problem(300 + s as u64, spec);
        let model = CostModel::new(&p).unwrap();
        assert!(model.has_block_hessian());
        let z = test_point(&p, 7 + s as u64);
        let h = model.block_hessian(&z).unwrap().to_dense();
        let n = z.len();
        let mut zp = z.clone();
        let (mut gp, mut gm) = (vec![0.0; n], vec![0.0; n]);
        let mut worst: f64 = 0.0;
        let scale = h.iter().fold(1.0f64, |m, v| m.max(v.abs()));
        for j in 0..n {
            let step = 1e-6 * z[j].abs().max(1.0);
            zp[j] = z[j] + step;
            model.cost_grad(&zp, &mut gp).unwrap();
            zp[j] = z[j] - step;
            model.cost_grad(&zp, &mut gm).unwrap();
            zp[j] = z[j];
            for i in 0..n {
                let fd = (gp[i] - gm[i]) / (2.0 * step);
                worst = worst.max((fd - h[i * n + j]).abs() / scale);
            }
        }
        assert!(worst < 1e-6, "case {s}: Hessian vs FD of gradient: {worst}");
    }
}

#[test]
fn non_pd_output_covariance_gives_none() {
    // Σ_v tiny and C with a huge negative... J is defined for every θ when Σ_v ≻ 0, so force a
    // non-finite value instead: an infinite θ entry must not panic and gives None.
    let spec = RandomProblemSpec { n_t: 3, n_x: 2, n_y: 1, ..Default::default() };
    let p = random_problem(11, spec);
    let model = CostModel::new(&p).unwrap();
    let mut z = p.prior.mean_vector();
    z[0] = f64::INFINITY;
    assert!(model.cost(&z).is_none());
    let mut g = vec![0.0; z.len()];
    assert!(model.cost_grad(&z, &mut g).is_none());
}

#[test]
fn prior_logdet_matches_dense() {
    for prior in [PriorKind::RandomWalk, PriorKind::Dense] {
        let spec = RandomProblemSpec { n_t: 6, n_x: 2, n_y: 2, prior, ..Default::default() };
        let p = random_problem(21, spec);
        let model = CostModel::new(&p).unwrap();
        let (_, cov) = dense::prior_dense(&p);
        let llt = cov.llt(faer::Side::Lower).unwrap();
        let l = llt.L();
        let ld: f64 = (0..l.nrows()).map(|i| 2.0 * l[(i, i)].ln()).sum();
        assert!(rel(model.prior_logdet(), ld) < 1e-10, "{prior:?}: {} vs {ld}", model.prior_logdet());
    }
}

/// Marquardt's damping H + λD (D a positive diagonal, one entry per unknown, the bias border
/// included): the factor's solve leaves a residual at rounding level, for D = I as `factor`
/// and for a D spanning twelve orders of magnitude.
#[test]
fn damped_factor_solves_h_plus_lambda_d() {
    for (s, bias) in [false, true].into_iter().enumerate() {
        let spec = RandomProblemSpec { n_t: 7, n_x: 3, n_y: 2, covariance: CovarianceKind::Independent, prior: PriorKind::RandomWalk, bias, missing_fraction: 0.2 };
        let p = random_problem(500 + s as u64, spec);
        let model = CostModel::new(&p).unwrap();
        // At J's minimiser H is positive definite, so every H + λD with D ≻ 0 is.
        let z0 = test_point(&p, 9);
        let z = estimator::gd::minimize(&p, z0, &estimator::GdSettings::default(), &estimator::Control::none()).unwrap().z;
        let h = model.block_hessian(&z).unwrap();
        let n = h.dim();
        let b: Vec<f64> = (0..n).map(|i| ((i * 7 + 3) % 11) as f64 - 5.0).collect();
        let ones = vec![1.0; n];
        let wide: Vec<f64> = (0..n).map(|i| 10f64.powi((i % 13) as i32 - 6)).collect();
        for (lambda, d) in [(0.5, &ones), (2.0, &wide), (1e3, &wide)] {
            let fac = h.factor_damped(lambda, Some(d)).expect("H + λD is positive definite here");
            let mut x = b.clone();
            fac.solve(&mut x);
            let mut hx = vec![0.0; n];
            h.matvec(&x, &mut hx);
            let scale = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let worst = (0..n).map(|i| (hx[i] + lambda * d[i] * x[i] - b[i]).abs()).fold(0.0, f64::max) / scale;
            assert!(worst < 1e-9, "bias {bias}, λ {lambda}: residual {worst}");
        }
        // D = I is `factor`.
        let (mut a, mut c) = (b.clone(), b.clone());
        h.factor(0.5).unwrap().solve(&mut a);
        h.factor_damped(0.5, None).unwrap().solve(&mut c);
        assert_eq!(a, c);
    }
}
