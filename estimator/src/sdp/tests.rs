//! Unit tests of the SDP stage: cone plumbing against problems with known answers, the structured
//! pieces (Σ_x⁻¹, prior whitening, batch marginals) against dense references, and the assembled
//! program against the LMIs written densely.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT};
use faer::{Mat, Side};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::assemble::{Triplets, assemble_with, packed_to_sym, svec_index, svec_scale, svec_to_mat, tri};
use super::structure::{BatchPlan, prior_whitening, spd_inverse, state_information};
use crate::problem::{MeasurementNoise, PerStep, Prior, Problem, SdpScaling, StateCovariance};

fn quiet() -> DefaultSettings<f64> {
    let mut s = DefaultSettings::default();
    s.verbose = false;
    s.tol_gap_abs = 1e-10;
    s.tol_gap_rel = 1e-10;
    s.tol_feas = 1e-10;
    s
}

fn random_spd(rng: &mut ChaCha8Rng, n: usize, scale: f64) -> Mat<f64> {
    let g = Mat::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
    let m = &g * g.transpose();
    Mat::from_fn(n, n, |i, j| scale * (m[(i, j)] + if i == j { 0.5 } else { 0.0 }))
}

/// A small random problem of the requested kind.
pub(super) fn random_problem(seed: u64, n_t: usize, n_x: usize, n_y: usize, propagated: bool, bias: bool, missing: bool) -> Problem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let nominal_state = Mat::from_fn(n_t, n_x, |_, _| rng.random_range(-2.0..2.0));
    let mut measurements = Mat::from_fn(n_t, n_y, |_, _| rng.random_range(-3.0..3.0));
    if missing {
        measurements[(0, 0)] = f64::NAN;
        if n_t > 2 {
            for i in 0..n_y {
                measurements[(2, i)] = f64::NAN;
            }
        }
    }
    let measurement_noise =
        MeasurementNoise::Blocks(PerStep::Varying((0..n_t).map(|_| random_spd(&mut rng, n_y, 0.1)).collect()));
    let state_covariance = if propagated {
        StateCovariance::Propagated {
            transition: PerStep::Varying(
                (0..n_t.saturating_sub(1))
                    .map(|_| Mat::from_fn(n_x, n_x, |i, j| if i == j { 0.9 } else { rng.random_range(-0.2..0.2) }))
                    .collect(),
            ),
            initial: random_spd(&mut rng, n_x, 0.5),
            process_noise: PerStep::Varying((0..n_t.saturating_sub(1)).map(|_| random_spd(&mut rng, n_x, 0.2)).collect()),
        }
    } else {
        StateCovariance::Independent { blocks: PerStep::Varying((0..n_t).map(|_| random_spd(&mut rng, n_x, 0.5)).collect()) }
    };
    let n_theta = n_x * n_y;
    let prior = Prior::RandomWalk {
        mean: Mat::from_fn(n_t, n_theta, |k, a| 1.0 + 0.1 * k as f64 + 0.05 * a as f64),
        initial_cov: random_spd(&mut rng, n_theta, 1.0),
        step_cov: PerStep::Varying((0..n_t.saturating_sub(1)).map(|_| random_spd(&mut rng, n_theta, 0.3)).collect()),
    };
    Problem::new(nominal_state, measurements, measurement_noise, state_covariance, prior, bias, SdpScaling::default())
        .expect("valid random problem")
}

/// Dense Σ_x of a problem (𝒜 Σ_wx 𝒜ᵀ by recursion for the propagated model).
pub(super) fn dense_state_cov(p: &Problem) -> Mat<f64> {
    let (n_t, n_x) = (p.n_t(), p.n_x());
    let mut s = Mat::zeros(n_t * n_x, n_t * n_x);
    match &p.state_covariance {
        StateCovariance::Independent { blocks } => {
            for k in 0..n_t {
                for i in 0..n_x {
                    for j in 0..n_x {
                        s[(k * n_x + i, k * n_x + j)] = blocks.at(k)[(i, j)];
                    }
                }
            }
        }
        StateCovariance::Propagated { transition, initial, process_noise } => {
            // Cov(x_k, x_l) = Φ(k,l) P_l for k ≥ l, Φ(k,l) = A_{k−1}…A_l
            let mut ps = vec![initial.clone()];
            for k in 0..n_t - 1 {
                let a = transition.at(k);
                ps.push(a * &ps[k] * a.transpose() + process_noise.at(k));
            }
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
        }
        StateCovariance::Dense(m) => s = m.clone(),
    }
    s
}

/// Dense Σ_θ of a random-walk prior: Cov(θ_k, θ_l) = Σ_θ0 + Σ_{j<min(k,l)} Σ_η,j.
fn dense_prior_cov(p: &Problem) -> Mat<f64> {
    let (n_t, n) = (p.n_t(), p.n_theta());
    let Prior::RandomWalk { initial_cov, step_cov, .. } = &p.prior else { panic!("random walk expected") };
    let mut cum = vec![initial_cov.clone()];
    for k in 0..n_t - 1 {
        cum.push(&cum[k] + step_cov.at(k));
    }
    Mat::from_fn(n_t * n, n_t * n, |r, c| cum[(r / n).min(c / n)][(r % n, c % n)])
}

#[test]
fn svec_layout_matches_clarabel_convention() {
    // index (a, c) = c(c+1)/2 + a, column by column
    let mut k = 0;
    for c in 0..5 {
        for a in 0..=c {
            assert_eq!(svec_index(a, c), k);
            assert_eq!(svec_index(c, a), k);
            k += 1;
        }
    }
    assert_eq!(k, tri(5));
}

#[test]
fn two_by_two_lmi_has_closed_form_optimum() {
    // minimise a + c  s.t. [[a, 1], [1, c]] ⪰ 0: optimum a = c = 1, objective 2.
    // svec of the matrix: (a, √2·1, c) = b − A x with x = (a, c).
    let mut t = Triplets::default();
    t.push(svec_index(0, 0), 0, -1.0);
    t.push(svec_index(1, 1), 1, -1.0);
    let a = t.into_csc(3, 2);
    let mut b = vec![0.0; 3];
    b[svec_index(0, 1)] = svec_scale(0, 1) * 1.0;
    let mut s = DefaultSolver::new(&CscMatrix::zeros((2, 2)), &[1.0, 1.0], &a, &b, &[SupportedConeT::PSDTriangleConeT(2)], quiet())
        .unwrap();
    s.solve();
    assert_eq!(s.solution.status, SolverStatus::Solved);
    assert!((s.solution.x[0] - 1.0).abs() < 1e-6, "a = {}", s.solution.x[0]);
    assert!((s.solution.x[1] - 1.0).abs() < 1e-6, "c = {}", s.solution.x[1]);
    assert!((s.solution.obj_val - 2.0).abs() < 1e-7);
    // a wrong off-diagonal scale (1 instead of √2) would give a = c = 1/√2
}

#[test]
fn nearest_psd_matrix_matches_eigenvalue_clipping() {
    // minimise t  s.t. ‖svec(X − G)‖ ≤ t, X ⪰ 0; ‖svec(·)‖ is the Frobenius norm, so the optimum is
    // the projection X* = V max(Λ, 0) Vᵀ, at distance ‖min(Λ, 0)‖.
    let n = 4;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let h = Mat::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
    let g = Mat::from_fn(n, n, |i, j| h[(i, j)] + h[(j, i)]);
    let evd = g.self_adjoint_eigen(Side::Lower).unwrap();
    let u = evd.U();
    let lam: Vec<f64> = (0..n).map(|k| evd.S()[k]).collect();
    assert!(lam[0] < -0.1, "test matrix must be indefinite");
    let xstar = Mat::from_fn(n, n, |i, j| (0..n).map(|k| u[(i, k)] * lam[k].max(0.0) * u[(j, k)]).sum::<f64>());
    let dist = (0..n).map(|k| lam[k].min(0.0).powi(2)).sum::<f64>().sqrt();

    let m = tri(n);
    // variables: packed X entries (unscaled, m), t
    let mut trip = Triplets::default();
    let mut b = vec![0.0; m + 1 + m];
    for c in 0..n {
        for a in 0..=c {
            let k = svec_index(a, c);
            let w = svec_scale(a, c);
            trip.push(k, k, -w); // PSD rows: s = svec(X)
            trip.push(m + 1 + k, k, -w); // SOC rows: s = w (X − G)
            b[m + 1 + k] = -w * g[(a, c)];
        }
    }
    trip.push(m, m, -1.0); // SOC head: t
    let a = trip.into_csc(2 * m + 1, m + 1);
    let mut q = vec![0.0; m + 1];
    q[m] = 1.0;
    let cones = [SupportedConeT::PSDTriangleConeT(n), SupportedConeT::SecondOrderConeT(m + 1)];
    let mut s = DefaultSolver::new(&CscMatrix::zeros((m + 1, m + 1)), &q, &a, &b, &cones, quiet()).unwrap();
    s.solve();
    assert_eq!(s.solution.status, SolverStatus::Solved);
    let x = packed_to_sym(&s.solution.x[..m], n);
    for i in 0..n {
        for j in 0..n {
            assert!((x[(i, j)] - xstar[(i, j)]).abs() < 1e-6, "X[{i},{j}] = {} vs {}", x[(i, j)], xstar[(i, j)]);
        }
    }
    assert!((s.solution.obj_val - dist).abs() < 1e-7);
    // the PSD slack read back with svec_to_mat is X itself
    let slack = svec_to_mat(&s.solution.s[..m], n);
    assert!((0..n).all(|i| (0..n).all(|j| (slack[(i, j)] - x[(i, j)]).abs() < 1e-9)));
}

#[test]
fn propagated_information_equals_dense_inverse() {
    let p = random_problem(3, 5, 3, 2, true, false, false);
    let info = state_information(&p).unwrap().to_dense();
    let dense = spd_inverse(&dense_state_cov(&p), "test").unwrap();
    let scale = dense.norm_max();
    let err = (&info - &dense).norm_max();
    assert!(err < 1e-10 * scale.max(1.0), "max error {err:e} (scale {scale:e})");
    // block-tridiagonal: nothing beyond the first off-diagonal block
    let n_x = p.n_x();
    for (r, c) in (0..info.nrows()).flat_map(|r| (0..info.ncols()).map(move |c| (r, c))) {
        if (r / n_x).abs_diff(c / n_x) > 1 {
            assert_eq!(info[(r, c)], 0.0);
        }
    }
}

#[test]
fn independent_information_is_blockwise_inverse() {
    let p = random_problem(4, 4, 3, 1, false, false, false);
    let info = state_information(&p).unwrap().to_dense();
    let dense = spd_inverse(&dense_state_cov(&p), "test").unwrap();
    assert!((&info - &dense).norm_max() < 1e-10 * dense.norm_max());
}

#[test]
fn random_walk_whitening_gives_dense_prior_quadratic_form() {
    let p = random_problem(5, 6, 2, 2, false, false, false);
    let w = prior_whitening(&p).unwrap();
    let sigma_inv = spd_inverse(&dense_prior_cov(&p), "test").unwrap();
    let mu = p.prior.mean_vector();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..5 {
        let theta: Vec<f64> = mu.iter().map(|m| m + rng.random_range(-1.0..1.0)).collect();
        let wv = w.apply(&theta);
        let fast: f64 = wv.iter().map(|v| v * v).sum();
        let d: Vec<f64> = theta.iter().zip(&mu).map(|(a, b)| a - b).collect();
        let n = d.len();
        let slow: f64 = (0..n).map(|i| (0..n).map(|j| d[i] * sigma_inv[(i, j)] * d[j]).sum::<f64>()).sum();
        assert!((fast - slow).abs() < 1e-9 * slow.max(1.0), "{fast} vs {slow}");
    }
}

#[test]
fn batch_marginals_match_dense_covariances() {
    let p = random_problem(6, 7, 2, 1, true, false, false);
    let full_x = dense_state_cov(&p);
    let full_th = dense_prior_cov(&p);
    let plan = BatchPlan::new(&p, 3);
    assert_eq!(plan.starts, vec![0, 3, 6]);
    assert_eq!(plan.lens, vec![3, 3, 1]);
    let (n_x, n_th) = (p.n_x(), p.n_theta());
    for i in 0..plan.len() {
        let sub = plan.problem(&p, i);
        let (k0, len) = (plan.starts[i], plan.lens[i]);
        let sx = dense_state_cov(&sub);
        let sth = dense_prior_cov(&sub);
        for r in 0..len * n_x {
            for c in 0..len * n_x {
                assert!((sx[(r, c)] - full_x[(k0 * n_x + r, k0 * n_x + c)]).abs() < 1e-10, "batch {i} Σ_x[{r},{c}]");
            }
        }
        for r in 0..len * n_th {
            for c in 0..len * n_th {
                assert!((sth[(r, c)] - full_th[(k0 * n_th + r, k0 * n_th + c)]).abs() < 1e-10, "batch {i} Σ_θ[{r},{c}]");
            }
        }
        sub.validate().expect("marginal problem is valid");
    }
}

/// The assembled program, evaluated at a random point, equals the LMIs written densely.
fn check_assembly_against_dense(p: &Problem, seed: u64) {
    let conic = assemble_with(p, false).unwrap();
    let l = &conic.layout;
    let (n_t, n_x, n_y) = (p.n_t(), p.n_x(), p.n_y());
    let n_theta = n_x * n_y;
    let N = l.n_obs();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x: Vec<f64> = (0..l.n_vars).map(|_| rng.random_range(-1.0..1.0)).collect();
    // s = b − A x
    let mut s = conic.b.clone();
    let a = &conic.A;
    for j in 0..a.n {
        for k in a.colptr[j]..a.colptr[j + 1] {
            s[a.rowval[k]] -= a.nzval[k] * x[j];
        }
    }
    let theta = &x[..n_t * n_theta];
    let bias = |i: usize| l.bias_var[i].map_or(0.0, |v| x[v]);
    let smat = packed_to_sym(&x[l.s_offset..l.s_offset + tri(N)], N);
    let pw = p.sdp_scaling.exponent();
    let (f1, f2) = (10f64.powf(pw), 10f64.powf(-pw));
    // dense C(θ) over observed rows, dense Σ_v over observed, dense Σ_x⁻¹
    let c = Mat::from_fn(N, n_t * n_x, |r, col| {
        let (k, i) = l.observed[r];
        if col / n_x == k { theta[k * n_theta + i * n_x + col % n_x] } else { 0.0 }
    });
    let sv = Mat::from_fn(N, N, |r, cc| {
        let ((k1, i1), (k2, i2)) = (l.observed[r], l.observed[cc]);
        match &p.measurement_noise {
            MeasurementNoise::Blocks(b) => if k1 == k2 { b.at(k1)[(i1, i2)] } else { 0.0 },
            MeasurementNoise::Dense(m) => m[(k1 * n_y + i1, k2 * n_y + i2)],
        }
    });
    let sxi = spd_inverse(&dense_state_cov(p), "test").unwrap();
    let d1 = N + n_t * n_x;
    let g1 = Mat::from_fn(d1, d1, |r, cc| match (r < N, cc < N) {
        (true, true) => f1 * (smat[(r, cc)] - sv[(r, cc)]),
        (true, false) => -c[(r, cc - N)],
        (false, true) => -c[(cc, r - N)],
        (false, false) => f2 * sxi[(r - N, cc - N)],
    });
    let got1 = svec_to_mat(&s[..tri(d1)], d1);
    let err1 = (&got1 - &g1).norm_max();
    assert!(err1 < 1e-9 * g1.norm_max().max(1.0), "LMI 1 differs by {err1:e}");
    let rvec: Vec<f64> = (0..N)
        .map(|r| {
            let (k, i) = l.observed[r];
            p.measurements[(k, i)] - (0..n_x).map(|j| theta[k * n_theta + i * n_x + j] * p.nominal_state[(k, j)]).sum::<f64>() - bias(i)
        })
        .collect();
    let g2 = Mat::from_fn(N + 1, N + 1, |r, cc| match (r < N, cc < N) {
        (true, true) => smat[(r, cc)],
        (true, false) => rvec[r],
        (false, true) => rvec[cc],
        (false, false) => x[l.gamma],
    });
    let base2 = tri(d1);
    let got2 = svec_to_mat(&s[base2..base2 + tri(N + 1)], N + 1);
    assert!((&got2 - &g2).norm_max() < 1e-10 * g2.norm_max().max(1.0), "LMI 2 differs");
    // SOC: (β + 1, β − 1, 2w)
    let base3 = base2 + tri(N + 1);
    let beta = x[l.beta];
    assert!((s[base3] - (beta + 1.0)).abs() < 1e-12);
    assert!((s[base3 + 1] - (beta - 1.0)).abs() < 1e-12);
    let w = prior_whitening(p).unwrap().apply(theta);
    for (r, wr) in w.iter().enumerate() {
        assert!((s[base3 + 2 + r] - 2.0 * wr).abs() < 1e-10);
    }
    assert_eq!(s.len(), base3 + 2 + w.len());
    // objective: tr(M S Mᵀ) + γ + β
    let qx: f64 = conic.q.iter().zip(&x).map(|(a, b)| a * b).sum();
    let tr = match &p.sdp_scaling.matrix_scale {
        None => (0..N).map(|a| smat[(a, a)]).sum::<f64>(),
        Some(m) => {
            let idx: Vec<usize> = l.observed.iter().map(|&(k, i)| k * n_y + i).collect();
            let mo = Mat::from_fn(N, N, |r, cc| m[(idx[r], idx[cc])]);
            let prod = &mo * &smat * mo.transpose();
            (0..N).map(|a| prod[(a, a)]).sum::<f64>()
        }
    };
    assert!((qx - (tr + x[l.gamma] + beta)).abs() < 1e-10 * qx.abs().max(1.0));
}

#[test]
fn assembly_matches_dense_lmis_independent() {
    check_assembly_against_dense(&random_problem(21, 4, 3, 2, false, true, true), 1);
}

#[test]
fn assembly_matches_dense_lmis_propagated_scaled() {
    let mut p = random_problem(22, 4, 2, 2, true, true, true);
    p.sdp_scaling.desired_snr = 25.0;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    p.sdp_scaling.matrix_scale = Some(Mat::from_fn(8, 8, |_, _| rng.random_range(-1.0..1.0)));
    check_assembly_against_dense(&p, 2);
}

#[test]
fn assembly_matches_dense_lmis_dense_models() {
    let base = random_problem(23, 3, 2, 1, true, false, false);
    let sx = dense_state_cov(&base);
    let mut p = base.clone();
    p.state_covariance = StateCovariance::Dense(sx);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    p.measurement_noise = MeasurementNoise::Dense(random_spd(&mut rng, 3, 0.1));
    let cov = dense_prior_cov(&base);
    p.prior = Prior::Dense { mean: base.prior.mean_vector(), cov };
    p.validate().unwrap();
    check_assembly_against_dense(&p, 3);
}

#[test]
fn csc_from_triplets_sorts_and_sums() {
    let mut t = Triplets::default();
    t.push(2, 1, 1.0);
    t.push(0, 1, 2.0);
    t.push(2, 1, 0.5);
    t.push(1, 0, 3.0);
    t.push(0, 0, 0.0); // dropped
    let m = t.into_csc(3, 2);
    assert!(m.check_format().is_ok());
    assert_eq!(m.colptr, vec![0, 1, 3]);
    assert_eq!(m.rowval, vec![1, 0, 2]);
    assert_eq!(m.nzval, vec![3.0, 2.0, 1.5]);
}

/// The split form of the first LMI (independent model, one output) gives the same solution as
/// the LMI written whole.
#[test]
fn split_first_lmi_gives_the_same_solution() {
    use super::{RunOptions, SdpSettings, solve_one};
    use crate::control::Control;
    for (seed, bias, missing, snr) in [(31, false, false, 15.0), (32, true, true, 15.0), (33, true, false, 25.0)] {
        let mut p = random_problem(seed, 6, 3, 1, false, bias, missing);
        p.sdp_scaling.desired_snr = snr;
        assert!(super::assemble::splits(&p, &super::assemble::observed_list(&p)));
        let ctl = Control::none();
        let s = SdpSettings::default();
        let run = |split| solve_one(&p, &s, &ctl, RunOptions { max_threads: 1, report_iterations: false, formulation: split, keep_s: true }).unwrap();
        let (a, b) = (run(super::Formulation::Split), run(super::Formulation::Whole));
        assert_eq!(a.status, "Solved");
        assert_eq!(b.status, "Solved");
        let dt = a.theta.iter().zip(&b.theta).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        // gap tolerance 1e-8 bounds θ errors by about its square root where the objective is flat
        assert!(dt < 2e-4, "seed {seed}: θ differs by {dt:e}");
        assert!((a.objective - b.objective).abs() < 1e-6 * b.objective.abs().max(1.0), "{} vs {}", a.objective, b.objective);
        let ds = (&a.s_matrix - &b.s_matrix).norm_max();
        assert!(ds < 1e-3 * b.s_matrix.norm_max().max(1.0), "seed {seed}: S differs by {ds:e}");
        assert!((a.gamma - b.gamma).abs() < 1e-4 * b.gamma.abs().max(1.0), "seed {seed}: γ {} vs {}", a.gamma, b.gamma);
    }
    // two outputs observed at a step: not splittable
    let p = random_problem(34, 4, 3, 2, false, false, false);
    assert!(!super::assemble::splits(&p, &super::assemble::observed_list(&p)));
}

/// The reduced form (S eliminated, second-order cones only) reaches the optimum of the SDP with
/// both LMIs written whole: same θ, b, β and objective; the recovered S and γ form a feasible
/// point of the whole SDP (checked against its PSD cones).
#[test]
fn reduced_form_gives_the_same_solution_as_the_whole_sdp() {
    use super::{Formulation, RunOptions, SdpSettings, solve_one};
    use crate::control::Control;
    for (seed, n_t, bias, missing, snr) in
        [(41, 6, false, false, 15.0), (42, 8, true, true, 15.0), (43, 5, true, false, 25.0), (44, 10, false, true, 10.0)]
    {
        let mut p = random_problem(seed, n_t, 3, 1, false, bias, missing);
        p.sdp_scaling.desired_snr = snr;
        assert!(super::reduced::applies(&p), "seed {seed}");
        let ctl = Control::none();
        let s = SdpSettings::default();
        let run = |f| solve_one(&p, &s, &ctl, RunOptions { max_threads: 1, report_iterations: false, formulation: f, keep_s: true }).unwrap();
        let (r, w) = (run(Formulation::Reduced), run(Formulation::Whole));
        assert_eq!(r.status, "Solved");
        assert_eq!(w.status, "Solved");
        let dt = r.theta.iter().zip(&w.theta).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(dt < 2e-4, "seed {seed}: θ differs by {dt:e}");
        let db = r.bias.iter().zip(&w.bias).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
        assert!(db < 2e-4, "seed {seed}: b differs by {db:e}");
        assert!((r.objective - w.objective).abs() < 1e-6 * w.objective.abs().max(1.0), "seed {seed}: {} vs {}", r.objective, w.objective);
        assert!((r.beta - w.beta).abs() < 1e-4 * w.beta.abs().max(1.0), "seed {seed}: β {} vs {}", r.beta, w.beta);
        let ds = (&r.s_matrix - &w.s_matrix).norm_max();
        assert!(ds < 1e-3 * w.s_matrix.norm_max().max(1.0), "seed {seed}: S differs by {ds:e}");
        // S ⪰ Σ_v + diag(c_aᵀ Σ_x c_a) exactly (by construction), and [S r; rᵀ γ] ⪰ 0
        let n = r.observed.len();
        let StateCovariance::Independent { blocks } = &p.state_covariance else { unreachable!() };
        let mut dmat = Mat::<f64>::zeros(n, n);
        let mut g2 = Mat::<f64>::zeros(n + 1, n + 1);
        for (a, &(k, i)) in r.observed.iter().enumerate() {
            let c: Vec<f64> = (0..3).map(|j| r.theta[k * 3 + j]).collect();
            let q: f64 = (0..3).map(|j| (0..3).map(|l| c[j] * blocks.at(k)[(j, l)] * c[l]).sum::<f64>()).sum();
            dmat[(a, a)] = p.measurement_noise.block(k, 1)[(0, 0)] + q;
            let res = p.measurements[(k, i)] - (0..3).map(|j| c[j] * p.nominal_state[(k, j)]).sum::<f64>() - r.bias[i];
            g2[(a, n)] = res;
            g2[(n, a)] = res;
        }
        for a in 0..n {
            for c in 0..n {
                g2[(a, c)] = r.s_matrix[(a, c)];
            }
        }
        g2[(n, n)] = r.gamma * (1.0 + 1e-9) + 1e-12;
        let eig = |m: &Mat<f64>| m.self_adjoint_eigenvalues(faer::Side::Lower).unwrap()[0];
        assert!(eig(&(&r.s_matrix - &dmat)) >= -1e-9 * dmat.norm_max(), "seed {seed}: S ⋡ D");
        assert!(eig(&g2) >= -1e-9 * g2.norm_max(), "seed {seed}: second LMI violated at the recovered point");
    }
    // two outputs observed at a step, or a matrix scale: not reducible
    let p = random_problem(45, 4, 3, 2, false, false, false);
    assert!(!super::reduced::applies(&p));
    let mut p = random_problem(46, 4, 3, 1, false, false, false);
    p.sdp_scaling.matrix_scale = Some(Mat::identity(4, 4));
    assert!(!super::reduced::applies(&p));
}

/// A Clarabel solver reused across batches of the same structure (data updated in place) gives
/// the solution of a fresh setup per batch to solver tolerance; a batch of another structure
/// gets its own setup.
#[test]
fn a_reused_solver_gives_the_fresh_setups_solution() {
    use super::{Formulation, RunOptions, SdpSettings, SolverCache, batch_problem, solve_one, solve_one_cached};
    use crate::control::Control;
    use crate::scenario::{SurveyCovariance, survey_line_problem};
    let ctl = Control::none();
    let s = SdpSettings::default();
    let opts = RunOptions { max_threads: 1, report_iterations: false, formulation: Formulation::Reduced, keep_s: false };
    for (row, n_t) in [(2usize, 36usize), (0, 36)] {
        let p = survey_line_problem(3, n_t, row, SurveyCovariance::Independent);
        let mut cache = SolverCache::default();
        let batches: Vec<(usize, usize)> = vec![(0, 10), (10, 10), (20, 10), (30, 6)];
        for (i, &(k0, len)) in batches.iter().enumerate() {
            let sub = batch_problem(&p, k0, len);
            assert!(super::reduced::applies(&sub));
            let fresh = solve_one(&sub, &s, &ctl, opts).unwrap();
            let reused = solve_one_cached(&sub, &s, &ctl, opts, Some(&mut cache)).unwrap();
            assert_eq!(fresh.status, "Solved");
            assert_eq!(reused.status, "Solved", "row {row} batch {i}");
            let scale = fresh.theta.iter().fold(1.0f64, |m, v| m.max(v.abs()));
            let dt = fresh.theta.iter().zip(&reused.theta).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
            assert!(dt < 1e-4 * scale, "row {row} batch {i}: θ differs by {dt:e} (scale {scale})");
            assert!(
                (fresh.objective - reused.objective).abs() < 1e-6 * fresh.objective.abs().max(1.0),
                "row {row} batch {i}: objective {} vs {}",
                fresh.objective,
                reused.objective
            );
        }
        // batches 1 and 2 reuse batch 0's solver (same length and pattern); the last, shorter
        // batch needs its own setup
        assert_eq!(cache.reuses, 2, "row {row}");
    }
}

/// The batched reduced SDP with shared solvers: parallel and serial give the same bits (which
/// batches share a solver depends on the plan only), and the warm start matches fresh setups.
#[test]
fn shared_solvers_are_reproducible_and_match_fresh_setups() {
    use super::{SdpSettings, warm_start};
    use crate::control::Control;
    use crate::scenario::{SurveyCovariance, survey_line_problem};
    let p = survey_line_problem(5, 95, 2, SurveyCovariance::Independent);
    let serial = SdpSettings { parallel_batches: false, ..SdpSettings::default() };
    let parallel = SdpSettings::default();
    let fresh = SdpSettings { reuse_solver: false, ..SdpSettings::default() };
    let a = warm_start(&p, Some(10), &serial, &Control::none()).unwrap();
    let f = warm_start(&p, Some(10), &fresh, &Control::none()).unwrap();
    for _ in 0..3 {
        let b = warm_start(&p, Some(10), &parallel, &Control::none()).unwrap();
        assert_eq!(a.z, b.z);
        assert_eq!(a.report.iterations, b.report.iterations);
    }
    assert_eq!(a.report.batches, 10);
    let scale = f.z.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    let dz = a.z.iter().zip(&f.z).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(dz < 1e-4 * scale, "shared vs fresh setups: z differs by {dz:e}");
    assert!((a.report.objective - f.report.objective).abs() < 1e-6 * f.report.objective.abs().max(1.0));
}
