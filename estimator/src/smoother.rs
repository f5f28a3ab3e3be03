//! The dual Kalman (RTS) smoother for θ with the output covariance held fixed.
//!
//! This is the closed-form comparison method of the SDP-GD paper, and one of the warm starts of
//! the GD stage ([`crate::settings::WarmStart::Smoother`]). It treats θ_k = vec(C_k) (row-major,
//! n_θ = n_y·n_x) as the state of a linear-Gaussian model whose dynamics are the random-walk prior,
//!
//! ```text
//! θ_0 ~ N(μ_0, Σ_θ0),   (θ_{k+1} − μ_{k+1}) = (θ_k − μ_k) + η_k,   η_k ~ N(0, Σ_η,k),
//! y_k = H_k θ_k + b + ε_k,   H_k = I_{n_y} ⊗ x̄_kᵀ,   ε_k ~ N(0, R_k),
//! R_k = C_k(μ_k) P_k C_k(μ_k)ᵀ + Σ_v,k,
//! ```
//!
//! i.e. the output covariance of J is frozen at the prior mean (C_k(μ_k) is the output map built
//! from the prior mean of step k) and the correlation of the output noise between steps is
//! dropped. P_k is the marginal covariance of the state deviation at step k
//! ([`marginal_state_covariances`]). The result is the exact posterior mean of θ (and b) under
//! that model; Kalman filter forward, Rauch–Tung–Striebel backward, O(n_T·n_θ³).
//!
//! **Bias.** With `estimate_bias` the state is augmented with the constant b, with the broad prior
//! b ~ N(0, σ_b² I), σ_b = [`BIAS_PRIOR_STD_FACTOR`]·max(1, max|y|) ([`bias_prior_std`]): a
//! thousand times the data scale, so the prior is practically flat but b stays identified even
//! for an output that is never observed (it then stays at 0). The augmented posterior mean is
//! computed by superposition rather than by carrying b in the filter state: the smoother is
//! linear in the data, so θ̂(b) = θ̂(0) + D b where column i of D is the smoother's response to
//! the data −e_i at every step, and b̂ solves the n_y × n_y normal equations of the profiled
//! quadratic. This is algebraically the same posterior mean as the augmented filter, but it
//! avoids the cancellation a covariance-form filter suffers when a variance of σ_b² meets a
//! measurement variance many orders of magnitude smaller.
//!
//! **Missing data.** NaN components of y_k are skipped (the update uses the observed rows of H_k
//! and the observed block of R_k; a step with nothing observed is a pure prediction).
//!
//! **Dense prior.** With [`Prior::Dense`] there is no recursion; the same linear-Gaussian
//! posterior mean is computed by a dense solve of size (number of observed samples)², for small
//! problems.

use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

use crate::control::{Control, Stage};
use crate::error::EstimatorError;
use crate::problem::{Prior, Problem, StateCovariance};

/// σ_b = `BIAS_PRIOR_STD_FACTOR` · max(1, max_k,i |y_k,i|): the prior standard deviation of each
/// bias component in the smoother.
pub const BIAS_PRIOR_STD_FACTOR: f64 = 1e3;

/// Steps processed between two checks of the cancellation token.
const STEP_BATCH: usize = 64;

/// The prior standard deviation σ_b of each bias component used by [`dual_kalman_smoother`]:
/// `BIAS_PRIOR_STD_FACTOR · max(1, max|y|)` over the observed measurements.
pub fn bias_prior_std(problem: &Problem) -> f64 {
    let mut scale: f64 = 1.0;
    for k in 0..problem.n_t() {
        for i in 0..problem.n_y() {
            let v = problem.measurements[(k, i)];
            if v.is_finite() {
                scale = scale.max(v.abs());
            }
        }
    }
    BIAS_PRIOR_STD_FACTOR * scale
}

/// P_k, the marginal covariance of the state deviation δx_k for every step (n_x × n_x each):
/// the block Σ_x,k (independent model), the propagated P_0 = Σ_x0, P_{k+1} = A_k P_k A_kᵀ + Σ_w,k
/// (propagated model), or the k-th diagonal block (dense Σ_x).
pub fn marginal_state_covariances(problem: &Problem) -> Vec<Mat<f64>> {
    let (n_t, n_x) = (problem.n_t(), problem.n_x());
    match &problem.state_covariance {
        StateCovariance::Independent { blocks } => (0..n_t).map(|k| blocks.at(k).clone()).collect(),
        StateCovariance::Propagated { transition, initial, process_noise } => {
            let mut out = Vec::with_capacity(n_t);
            let mut p = initial.clone();
            for k in 0..n_t {
                if k > 0 {
                    let a = transition.at(k - 1);
                    let next = a * &p * a.transpose() + process_noise.at(k - 1);
                    p = symmetrized(&next);
                }
                out.push(p.clone());
            }
            out
        }
        StateCovariance::Dense(m) => {
            (0..n_t).map(|k| Mat::from_fn(n_x, n_x, |i, j| m[(k * n_x + i, k * n_x + j)])).collect()
        }
    }
}

/// R_k = C_k(μ_k) P_k C_k(μ_k)ᵀ + Σ_v,k for every step (n_y × n_y each): the output covariance
/// held fixed at the prior mean, as the smoother uses it. For a dense Σ_v, Σ_v,k is its k-th
/// diagonal block.
pub fn output_noise_covariances(problem: &Problem) -> Vec<Mat<f64>> {
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let mu = prior_mean_matrix(problem);
    let p = marginal_state_covariances(problem);
    (0..n_t)
        .map(|k| {
            let c = Mat::from_fn(n_y, n_x, |i, j| mu[(k, i * n_x + j)]);
            let r = &c * &p[k] * c.transpose() + problem.measurement_noise.block(k, n_y);
            symmetrized(&r)
        })
        .collect()
}

/// Closed-form smoothed θ (and b, when estimated) as z = [θ; b] (θ time-major, C_k row-major).
///
/// The exact posterior mean of the linear-Gaussian model described in the module documentation.
/// Checks `ctl.cancelled()` every 64 steps (and around the dense factorisation) and reports
/// [`Stage::Smoother`] progress with the number of steps filtered and the running
/// prediction-error sum Σ_k (log det S_k + e_kᵀ S_k⁻¹ e_k) of the filter (bias taken as 0).
pub fn dual_kalman_smoother(problem: &Problem, ctl: &Control) -> Result<Vec<f64>, EstimatorError> {
    problem.validate()?;
    if ctl.cancelled() {
        return Err(EstimatorError::Cancelled);
    }
    let noise = output_noise_covariances(problem);
    match &problem.prior {
        Prior::RandomWalk { .. } => rts(problem, &noise, ctl),
        Prior::Dense { .. } => dense(problem, &noise, ctl),
    }
}

/// μ_θ as an n_T × n_θ matrix, for either prior form.
fn prior_mean_matrix(problem: &Problem) -> Mat<f64> {
    match &problem.prior {
        Prior::RandomWalk { mean, .. } => mean.clone(),
        Prior::Dense { mean, .. } => {
            let n_theta = problem.n_theta();
            Mat::from_fn(problem.n_t(), n_theta, |k, a| mean[k * n_theta + a])
        }
    }
}

fn symmetrized(m: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| 0.5 * (m[(i, j)] + m[(j, i)]))
}

fn numerical(reason: String) -> EstimatorError {
    EstimatorError::Numerical { stage: "smoother".into(), reason }
}

/// Observed output indices at step k.
fn observed_rows(problem: &Problem, k: usize) -> Vec<usize> {
    (0..problem.n_y()).filter(|&i| problem.observed(k, i)).collect()
}

/// Kalman filter + RTS smoother on δ_k = θ_k − μ_k, with 1 + n_y (bias) right-hand sides.
fn rts(problem: &Problem, noise: &[Mat<f64>], ctl: &Control) -> Result<Vec<f64>, EstimatorError> {
    let Prior::RandomWalk { mean: mu, initial_cov, step_cov } = &problem.prior else {
        unreachable!("rts is called for the random-walk prior only")
    };
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let n_theta = problem.n_theta();
    let bias = problem.estimate_bias;
    // Column 0: the data response; columns 1..=n_y: the response to a unit bias in output i.
    let n_col = if bias { 1 + n_y } else { 1 };
    let x_bar = &problem.nominal_state;

    let mut m_filt: Vec<Mat<f64>> = Vec::with_capacity(n_t);
    let mut p_filt: Vec<Mat<f64>> = Vec::with_capacity(n_t);
    // p_pred[k] = Cov[δ_k | y_0..y_{k−1}] (p_pred[0] = Σ_θ0).
    let mut p_pred: Vec<Mat<f64>> = Vec::with_capacity(n_t);
    let mut pe_sum = 0.0;

    for k in 0..n_t {
        if k % STEP_BATCH == 0 && k > 0 {
            if ctl.cancelled() {
                return Err(EstimatorError::Cancelled);
            }
            ctl.report(Stage::Smoother, k, pe_sum);
        }
        let (mut m, mut p) = if k == 0 {
            (Mat::<f64>::zeros(n_theta, n_col), initial_cov.clone())
        } else {
            (m_filt[k - 1].clone(), symmetrized(&(&p_filt[k - 1] + step_cov.at(k - 1))))
        };
        p_pred.push(p.clone());
        let obs = observed_rows(problem, k);
        if !obs.is_empty() {
            let n_o = obs.len();
            // H_o (n_o × n_θ): row r selects C_k[obs[r], :] · x̄_k.
            let h = Mat::from_fn(n_o, n_theta, |r, a| {
                let i = obs[r];
                if a / n_x == i { x_bar[(k, a % n_x)] } else { 0.0 }
            });
            let r_o = Mat::from_fn(n_o, n_o, |r, s| noise[k][(obs[r], obs[s])]);
            let hm = &h * &m;
            let innov = Mat::from_fn(n_o, n_col, |r, c| {
                let i = obs[r];
                let data = if c == 0 {
                    let mut pred = 0.0;
                    for j in 0..n_x {
                        pred += mu[(k, i * n_x + j)] * x_bar[(k, j)];
                    }
                    problem.measurements[(k, i)] - pred
                } else if c - 1 == i {
                    -1.0
                } else {
                    0.0
                };
                data - hm[(r, c)]
            });
            let pht = &p * h.transpose();
            let s = symmetrized(&(&h * &pht + &r_o));
            let llt = s
                .llt(Side::Lower)
                .map_err(|_| numerical(format!("innovation covariance at step {k} is not positive definite")))?;
            // Kᵀ = S⁻¹ H P.
            let kt = llt.solve(pht.transpose());
            m = &m + kt.transpose() * &innov;
            p = symmetrized(&(&p - &pht * &kt));
            // Prediction-error term for the progress report (column 0).
            let e0 = Mat::from_fn(n_o, 1, |r, _| innov[(r, 0)]);
            let w = llt.solve(&e0);
            let mut quad = 0.0;
            for r in 0..n_o {
                quad += e0[(r, 0)] * w[(r, 0)];
            }
            let l = llt.L();
            let mut logdet = 0.0;
            for r in 0..n_o {
                logdet += 2.0 * l[(r, r)].ln();
            }
            pe_sum += logdet + quad;
        }
        m_filt.push(m);
        p_filt.push(p);
    }
    ctl.report(Stage::Smoother, n_t, pe_sum);

    // RTS backward pass: m_s[k] = m_f[k] + G_k (m_s[k+1] − m_f[k]),  G_k = P_f[k] P_pred[k+1]⁻¹.
    let mut m_s: Vec<Mat<f64>> = vec![Mat::zeros(0, 0); n_t];
    m_s[n_t - 1] = m_filt[n_t - 1].clone();
    for k in (0..n_t.saturating_sub(1)).rev() {
        if (n_t - 1 - k) % STEP_BATCH == 0 && ctl.cancelled() {
            return Err(EstimatorError::Cancelled);
        }
        let llt = p_pred[k + 1]
            .llt(Side::Lower)
            .map_err(|_| numerical(format!("predicted covariance at step {} is not positive definite", k + 1)))?;
        // Gᵀ = P_pred[k+1]⁻¹ P_f[k].
        let gt = llt.solve(&p_filt[k]);
        let diff = &m_s[k + 1] - &m_filt[k];
        m_s[k] = &m_filt[k] + gt.transpose() * &diff;
    }

    // θ̂(b) = μ + D0 + D b.
    let b = if bias { solve_bias_rts(problem, noise, &m_s, mu)? } else { Vec::new() };
    let mut z = Vec::with_capacity(problem.n_decision());
    for k in 0..n_t {
        for a in 0..n_theta {
            let mut v = mu[(k, a)] + m_s[k][(a, 0)];
            for (i, bi) in b.iter().enumerate() {
                v += m_s[k][(a, 1 + i)] * bi;
            }
            z.push(v);
        }
    }
    z.extend_from_slice(&b);
    Ok(z)
}

/// b̂ from the profiled quadratic: (Σ_k E_kᵀ R_k⁻¹ M_k + I/σ_b²) b = Σ_k E_kᵀ R_k⁻¹ r0_k, with
/// r0_k = y_k − H_k(μ_k + D0_k) and M_k = H_k D_k + E_k (observed rows only).
fn solve_bias_rts(
    problem: &Problem,
    noise: &[Mat<f64>],
    m_s: &[Mat<f64>],
    mu: &Mat<f64>,
) -> Result<Vec<f64>, EstimatorError> {
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let x_bar = &problem.nominal_state;
    let sb = bias_prior_std(problem);
    let mut lhs = Mat::from_fn(n_y, n_y, |i, j| if i == j { 1.0 / (sb * sb) } else { 0.0 });
    let mut rhs = Mat::<f64>::zeros(n_y, 1);
    for k in 0..n_t {
        let obs = observed_rows(problem, k);
        if obs.is_empty() {
            continue;
        }
        let n_o = obs.len();
        // (H_k X)_r = Σ_j x̄_k[j] X[obs[r]·n_x + j].
        let h_of = |col: usize, r: usize| {
            let i = obs[r];
            let mut s = 0.0;
            for j in 0..n_x {
                s += x_bar[(k, j)] * m_s[k][(i * n_x + j, col)];
            }
            s
        };
        let r0 = Mat::from_fn(n_o, 1, |r, _| {
            let i = obs[r];
            let mut pred = 0.0;
            for j in 0..n_x {
                pred += mu[(k, i * n_x + j)] * x_bar[(k, j)];
            }
            problem.measurements[(k, i)] - pred - h_of(0, r)
        });
        let mk = Mat::from_fn(n_o, n_y, |r, i| h_of(1 + i, r) + if obs[r] == i { 1.0 } else { 0.0 });
        let r_o = Mat::from_fn(n_o, n_o, |r, s| noise[k][(obs[r], obs[s])]);
        let llt = r_o
            .llt(Side::Lower)
            .map_err(|_| numerical(format!("output covariance R_k at step {k} is not positive definite")))?;
        let w_r0 = llt.solve(&r0);
        let w_m = llt.solve(&mk);
        for (r, &i) in obs.iter().enumerate() {
            rhs[(i, 0)] += w_r0[(r, 0)];
            for j in 0..n_y {
                lhs[(i, j)] += w_m[(r, j)];
            }
        }
    }
    let lhs = symmetrized(&lhs);
    let llt =
        lhs.llt(Side::Lower).map_err(|_| numerical("the bias normal equations are not positive definite".into()))?;
    let b = llt.solve(&rhs);
    Ok((0..n_y).map(|i| b[(i, 0)]).collect())
}

/// Dense posterior mean for [`Prior::Dense`]: θ̂ = μ + Σ_θ Hᵀ S⁻¹ (y − Hμ − E b̂),
/// S = H Σ_θ Hᵀ + R, b̂ = (Eᵀ S⁻¹ E + I/σ_b²)⁻¹ Eᵀ S⁻¹ (y − Hμ) (generalised least squares).
fn dense(problem: &Problem, noise: &[Mat<f64>], ctl: &Control) -> Result<Vec<f64>, EstimatorError> {
    let Prior::Dense { mean: mu, cov } = &problem.prior else {
        unreachable!("dense is called for the dense prior only")
    };
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let n_theta = problem.n_theta();
    let n = n_t * n_theta;
    let x_bar = &problem.nominal_state;
    let obs: Vec<(usize, usize)> =
        (0..n_t).flat_map(|k| (0..n_y).map(move |i| (k, i))).filter(|&(k, i)| problem.observed(k, i)).collect();
    let n_o = obs.len();
    // (H Σ_θ)[r, :] = Σ_j x̄_k[j] Σ_θ[k n_θ + i n_x + j, :].
    let h_sigma = Mat::from_fn(n_o, n, |r, a| {
        let (k, i) = obs[r];
        let mut s = 0.0;
        for j in 0..n_x {
            s += x_bar[(k, j)] * cov[(k * n_theta + i * n_x + j, a)];
        }
        s
    });
    let s = Mat::from_fn(n_o, n_o, |r, c| {
        let (k, i) = obs[c];
        let mut v = 0.0;
        for j in 0..n_x {
            v += h_sigma[(r, k * n_theta + i * n_x + j)] * x_bar[(k, j)];
        }
        let (k_r, i_r) = obs[r];
        if k_r == k {
            v += noise[k][(i_r, i)];
        }
        v
    });
    let s = symmetrized(&s);
    if ctl.cancelled() {
        return Err(EstimatorError::Cancelled);
    }
    let llt = s
        .llt(Side::Lower)
        .map_err(|_| numerical("the dense output covariance H Σ_θ Hᵀ + R is not positive definite".into()))?;
    if ctl.cancelled() {
        return Err(EstimatorError::Cancelled);
    }
    let mut d = Mat::from_fn(n_o, 1, |r, _| {
        let (k, i) = obs[r];
        let mut pred = 0.0;
        for j in 0..n_x {
            pred += mu[k * n_theta + i * n_x + j] * x_bar[(k, j)];
        }
        problem.measurements[(k, i)] - pred
    });
    let mut pe_sum = 0.0;
    {
        let w_d = llt.solve(&d);
        let l = llt.L();
        for r in 0..n_o {
            pe_sum += 2.0 * l[(r, r)].ln() + d[(r, 0)] * w_d[(r, 0)];
        }
    }
    let mut b = Vec::new();
    if problem.estimate_bias {
        let e = Mat::from_fn(n_o, n_y, |r, i| if obs[r].1 == i { 1.0 } else { 0.0 });
        let w_e = llt.solve(&e);
        let w_d = llt.solve(&d);
        let sb = bias_prior_std(problem);
        let mut lhs = Mat::from_fn(n_y, n_y, |i, j| if i == j { 1.0 / (sb * sb) } else { 0.0 });
        let mut rhs = Mat::<f64>::zeros(n_y, 1);
        for (r, &(_, i)) in obs.iter().enumerate() {
            rhs[(i, 0)] += w_d[(r, 0)];
            for j in 0..n_y {
                lhs[(i, j)] += w_e[(r, j)];
            }
        }
        let lhs = symmetrized(&lhs);
        let bl = lhs
            .llt(Side::Lower)
            .map_err(|_| numerical("the bias normal equations are not positive definite".into()))?
            .solve(&rhs);
        b = (0..n_y).map(|i| bl[(i, 0)]).collect();
        for (r, &(_, i)) in obs.iter().enumerate() {
            d[(r, 0)] -= b[i];
        }
    }
    let w = llt.solve(&d);
    let delta = h_sigma.transpose() * &w;
    ctl.report(Stage::Smoother, n_t, pe_sum);
    let mut z: Vec<f64> = (0..n).map(|a| mu[a] + delta[(a, 0)]).collect();
    z.extend_from_slice(&b);
    Ok(z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::CancelToken;
    use crate::problem::{MeasurementNoise, PerStep, SdpScaling};

    fn scalar_problem(y: Vec<f64>, bias: bool) -> Problem {
        let n_t = y.len();
        Problem::new(
            Mat::from_fn(n_t, 1, |_, _| 1.0),
            Mat::from_fn(n_t, 1, |k, _| y[k]),
            MeasurementNoise::Blocks(PerStep::Constant(Mat::from_fn(1, 1, |_, _| 0.5))),
            StateCovariance::Independent { blocks: PerStep::Constant(Mat::from_fn(1, 1, |_, _| 0.5)) },
            Prior::random_walk(n_t, &[0.0], &[0.0], Mat::from_fn(1, 1, |_, _| 4.0), Mat::from_fn(1, 1, |_, _| 0.25)),
            bias,
            SdpScaling::default(),
        )
        .unwrap()
    }

    /// One step, scalar: the posterior mean is the textbook μ + Σ/(Σ + R)·(y − μ).
    #[test]
    fn one_step_scalar_posterior() {
        let p = scalar_problem(vec![3.0], false);
        let z = dual_kalman_smoother(&p, &Control::none()).unwrap();
        // R = C(μ)² P + Σ_v = 0 + 0.5 (prior mean C = 0).
        let expected = 4.0 / (4.0 + 0.5) * 3.0;
        assert!((z[0] - expected).abs() < 1e-14, "{} vs {expected}", z[0]);
    }

    /// A missing sample is skipped: the result equals the problem with that step's data absent,
    /// and the value at the missing step is interpolated between its neighbours' information.
    #[test]
    fn missing_step_is_a_pure_prediction() {
        let p = scalar_problem(vec![1.0, f64::NAN, 2.0], false);
        let z = dual_kalman_smoother(&p, &Control::none()).unwrap();
        assert!(z.iter().all(|v| v.is_finite()));
        // Symmetric random walk with equal information at both ends of the gap: θ_1 is the mean
        // of θ_0 and θ_2.
        assert!((z[1] - 0.5 * (z[0] + z[2])).abs() < 1e-12);
    }

    #[test]
    fn cancellation_is_honoured() {
        let p = scalar_problem(vec![1.0; 200], true);
        let token = CancelToken::new();
        token.cancel();
        let ctl = Control { cancel: token, ..Control::none() };
        assert_eq!(dual_kalman_smoother(&p, &ctl), Err(EstimatorError::Cancelled));
    }
}
