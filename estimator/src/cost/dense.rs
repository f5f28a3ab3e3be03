//! Dense O(n_T³) reference evaluation of J and ∇J (test oracle and fallback for problems
//! without recognised structure).
//!
//! Everything is formed as in the method note, with no structure exploited:
//! Σ_x densely from any state-covariance model (propagated: 𝒜 Σ_wx 𝒜ᵀ), Σ_θ densely from any
//! prior (random walk: 𝒟 blockdiag(Σ_θ0, Σ_η,0, …) 𝒟ᵀ), Σ_y = C_O Σ_x C_Oᵀ + Σ_v[O,O] over the
//! observed entries O only, and the gradient from the matrix formulas
//!
//! ```text
//! ∂/∂C  [log det Σ_y + eᵀ Σ_y⁻¹ e] = 2 (Σ_y⁻¹ − α αᵀ) C_O Σ_x − 2 α x̄ᵀ,   α = Σ_y⁻¹ e,
//! ∂/∂b  = −2 Σ_rows α,     ∂/∂θ (θ−μ)ᵀ Σ_θ⁻¹ (θ−μ) = 2 Σ_θ⁻¹ (θ − μ),
//! ```
//!
//! keeping the block-diagonal entries of the C-gradient (those are the free parameters).

use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Mat, Scale, Side};

use crate::problem::{MeasurementNoise, Prior, Problem, StateCovariance};
use crate::result::CostTerms;

/// Σ_x as a dense (n_T·n_x)² matrix, from any state-covariance model.
pub fn state_covariance_dense(problem: &Problem) -> Mat<f64> {
    let (n_t, n_x) = (problem.n_t(), problem.n_x());
    let n = n_t * n_x;
    match &problem.state_covariance {
        StateCovariance::Independent { blocks } => {
            let mut m = Mat::zeros(n, n);
            for k in 0..n_t {
                let b = blocks.at(k);
                for i in 0..n_x {
                    for j in 0..n_x {
                        m[(k * n_x + i, k * n_x + j)] = b[(i, j)];
                    }
                }
            }
            m
        }
        StateCovariance::Dense(m) => m.clone(),
        StateCovariance::Propagated { transition, initial, process_noise } => {
            // 𝒜[k, l] = A_{k−1} ⋯ A_l (identity for k = l); Σ_wx = blockdiag(Σ_x0, Σ_w,0, …).
            let mut lift = Mat::<f64>::zeros(n, n);
            for l in 0..n_t {
                let mut phi = Mat::<f64>::identity(n_x, n_x);
                for k in l..n_t {
                    if k > l {
                        phi = transition.at(k - 1) * &phi;
                    }
                    for i in 0..n_x {
                        for j in 0..n_x {
                            lift[(k * n_x + i, l * n_x + j)] = phi[(i, j)];
                        }
                    }
                }
            }
            let mut w = Mat::<f64>::zeros(n, n);
            for l in 0..n_t {
                let b = if l == 0 { initial } else { process_noise.at(l - 1) };
                for i in 0..n_x {
                    for j in 0..n_x {
                        w[(l * n_x + i, l * n_x + j)] = b[(i, j)];
                    }
                }
            }
            let m = &lift * &w * lift.transpose();
            Mat::from_fn(n, n, |i, j| 0.5 * (m[(i, j)] + m[(j, i)]))
        }
    }
}

/// Σ_v as a dense (n_T·n_y)² matrix.
pub fn measurement_noise_dense(problem: &Problem) -> Mat<f64> {
    let (n_t, n_y) = (problem.n_t(), problem.n_y());
    match &problem.measurement_noise {
        MeasurementNoise::Dense(m) => m.clone(),
        MeasurementNoise::Blocks(b) => {
            let mut m = Mat::zeros(n_t * n_y, n_t * n_y);
            for k in 0..n_t {
                let bk = b.at(k);
                for i in 0..n_y {
                    for j in 0..n_y {
                        m[(k * n_y + i, k * n_y + j)] = bk[(i, j)];
                    }
                }
            }
            m
        }
    }
}

/// The prior mean μ_θ and the dense prior covariance Σ_θ ((n_T·n_θ)²) from any prior.
pub fn prior_dense(problem: &Problem) -> (Vec<f64>, Mat<f64>) {
    let (n_t, n_th) = (problem.n_t(), problem.n_theta());
    let n = n_t * n_th;
    match &problem.prior {
        Prior::Dense { mean, cov } => (mean.clone(), cov.clone()),
        Prior::RandomWalk { initial_cov, step_cov, .. } => {
            // θ − μ = 𝒟 η, 𝒟[k, l] = I for l ≤ k; η ~ N(0, blockdiag(Σ_θ0, Σ_η,0, …)).
            let d = Mat::from_fn(n, n, |r, c| if c / n_th <= r / n_th && c % n_th == r % n_th { 1.0 } else { 0.0 });
            let mut q = Mat::<f64>::zeros(n, n);
            for l in 0..n_t {
                let b = if l == 0 { initial_cov } else { step_cov.at(l - 1) };
                for i in 0..n_th {
                    for j in 0..n_th {
                        q[(l * n_th + i, l * n_th + j)] = b[(i, j)];
                    }
                }
            }
            let m = &d * &q * d.transpose();
            (problem.prior.mean_vector(), Mat::from_fn(n, n, |i, j| 0.5 * (m[(i, j)] + m[(j, i)])))
        }
    }
}

/// Constant dense data of the likelihood term, formed once.
pub(crate) struct DenseData {
    n_t: usize,
    n_x: usize,
    n_y: usize,
    bias: bool,
    /// Observed entries (k, i) in time-major order.
    observed: Vec<(usize, usize)>,
    /// Σ_x, (n_T·n_x)².
    sx: Mat<f64>,
    /// Σ_v[O, O].
    sv_obs: Mat<f64>,
    /// x̄ stacked, n_T·n_x.
    xbar: Vec<f64>,
    /// y_O.
    y_obs: Vec<f64>,
}

impl DenseData {
    pub(crate) fn new(problem: &Problem) -> DenseData {
        let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
        let observed: Vec<(usize, usize)> =
            (0..n_t).flat_map(|k| (0..n_y).map(move |i| (k, i))).filter(|&(k, i)| problem.observed(k, i)).collect();
        let sv = measurement_noise_dense(problem);
        let sv_obs = Mat::from_fn(observed.len(), observed.len(), |r, s| {
            let ((k, i), (l, j)) = (observed[r], observed[s]);
            sv[(k * n_y + i, l * n_y + j)]
        });
        let xbar = (0..n_t * n_x).map(|r| problem.nominal_state[(r / n_x, r % n_x)]).collect();
        let y_obs = observed.iter().map(|&(k, i)| problem.measurements[(k, i)]).collect();
        DenseData {
            n_t,
            n_x,
            n_y,
            bias: problem.estimate_bias,
            observed,
            sx: state_covariance_dense(problem),
            sv_obs,
            xbar,
            y_obs,
        }
    }

    /// log det Σ_y, the weighted residual, and (when `grad` is given) the data-term gradient
    /// written into `grad` (overwriting its θ and b entries).
    pub(crate) fn eval(&self, z: &[f64], grad: Option<&mut [f64]>) -> Option<(f64, f64)> {
        let (n_t, n_x, n_y) = (self.n_t, self.n_x, self.n_y);
        let n_th = n_x * n_y;
        let nobs = self.observed.len();
        // C_O: rows (k, i) hold θ_k[i, :] in columns k·n_x ..
        let mut c = Mat::<f64>::zeros(nobs, n_t * n_x);
        for (r, &(k, i)) in self.observed.iter().enumerate() {
            for j in 0..n_x {
                c[(r, k * n_x + j)] = z[k * n_th + i * n_x + j];
            }
        }
        let f = &c * &self.sx; // C_O Σ_x
        let sy = &f * c.transpose() + &self.sv_obs;
        let sy = Mat::from_fn(nobs, nobs, |i, j| 0.5 * (sy[(i, j)] + sy[(j, i)]));
        let llt = sy.llt(Side::Lower).ok()?;
        let l = llt.L();
        let mut logdet = 0.0;
        for i in 0..nobs {
            logdet += 2.0 * l[(i, i)].ln();
        }
        let xbar = Mat::from_fn(n_t * n_x, 1, |r, _| self.xbar[r]);
        let cx = &c * &xbar;
        let e = Mat::from_fn(nobs, 1, |r, _| {
            let (_, i) = self.observed[r];
            let b = if self.bias { z[n_t * n_th + i] } else { 0.0 };
            self.y_obs[r] - cx[(r, 0)] - b
        });
        let alpha = llt.solve(&e);
        let mut resid = 0.0;
        for r in 0..nobs {
            resid += e[(r, 0)] * alpha[(r, 0)];
        }
        if !(logdet.is_finite() && resid.is_finite()) {
            return None;
        }
        if let Some(grad) = grad {
            let sinv = llt.inverse();
            let w = Mat::from_fn(nobs, nobs, |i, j| sinv[(i, j)] - alpha[(i, 0)] * alpha[(j, 0)]);
            let g = Scale(2.0) * (&w * &f) - Scale(2.0) * (&alpha * xbar.transpose());
            for v in grad[..n_t * n_th].iter_mut() {
                *v = 0.0;
            }
            for (r, &(k, i)) in self.observed.iter().enumerate() {
                for j in 0..n_x {
                    grad[k * n_th + i * n_x + j] = g[(r, k * n_x + j)];
                }
            }
            if self.bias {
                for v in grad[n_t * n_th..].iter_mut() {
                    *v = 0.0;
                }
                for (r, &(_, i)) in self.observed.iter().enumerate() {
                    grad[n_t * n_th + i] -= 2.0 * alpha[(r, 0)];
                }
            }
        }
        Some((logdet, resid))
    }

    /// Smoothed states E[x | y] (n_T × n_x) and the diagonal blocks of Cov[x | y], from the dense
    /// Gaussian conditional: x̄ + Σ_x C_Oᵀ Σ_y⁻¹ e and Σ_x − Σ_x C_Oᵀ Σ_y⁻¹ C_O Σ_x.
    pub(crate) fn conditional_states(&self, z: &[f64]) -> Option<(Mat<f64>, Vec<Mat<f64>>)> {
        let (n_t, n_x, n_y) = (self.n_t, self.n_x, self.n_y);
        let n_th = n_x * n_y;
        let nobs = self.observed.len();
        let mut c = Mat::<f64>::zeros(nobs, n_t * n_x);
        for (r, &(k, i)) in self.observed.iter().enumerate() {
            for j in 0..n_x {
                c[(r, k * n_x + j)] = z[k * n_th + i * n_x + j];
            }
        }
        let f = &c * &self.sx;
        let sy = &f * c.transpose() + &self.sv_obs;
        let sy = Mat::from_fn(nobs, nobs, |i, j| 0.5 * (sy[(i, j)] + sy[(j, i)]));
        let llt = sy.llt(Side::Lower).ok()?;
        let xbar = Mat::from_fn(n_t * n_x, 1, |r, _| self.xbar[r]);
        let cx = &c * &xbar;
        let e = Mat::from_fn(nobs, 1, |r, _| {
            let (_, i) = self.observed[r];
            let b = if self.bias { z[n_t * n_th + i] } else { 0.0 };
            self.y_obs[r] - cx[(r, 0)] - b
        });
        let alpha = llt.solve(&e);
        let mean = f.transpose() * &alpha;
        let sol = llt.solve(&f); // Σ_y⁻¹ C_O Σ_x
        let means = Mat::from_fn(n_t, n_x, |k, j| self.xbar[k * n_x + j] + mean[(k * n_x + j, 0)]);
        let mut covs = Vec::with_capacity(n_t);
        for k in 0..n_t {
            let mut m = Mat::zeros(n_x, n_x);
            for a in 0..n_x {
                for b in 0..n_x {
                    let (ra, rb) = (k * n_x + a, k * n_x + b);
                    let mut s = self.sx[(ra, rb)];
                    for r in 0..nobs {
                        s -= f[(r, ra)] * sol[(r, rb)];
                    }
                    m[(a, b)] = s;
                }
            }
            let m = Mat::from_fn(n_x, n_x, |a, b| 0.5 * (m[(a, b)] + m[(b, a)]));
            covs.push(m);
        }
        Some((means, covs))
    }
}

/// J, its terms and ∇J at z = [θ; b], forming Σ_y(θ) densely. `None` when Σ_y is not PD.
pub fn cost_grad(problem: &Problem, z: &[f64]) -> Option<(CostTerms, Vec<f64>)> {
    let n_t = problem.n_t();
    let n_th = problem.n_theta();
    let data = DenseData::new(problem);
    let mut grad = vec![0.0; problem.n_decision()];
    let (logdet, residual) = data.eval(z, Some(&mut grad))?;
    let (mean, cov) = prior_dense(problem);
    let llt = cov.llt(Side::Lower).ok()?;
    let n = n_t * n_th;
    let delta = Mat::from_fn(n, 1, |i, _| z[i] - mean[i]);
    let w = llt.solve(&delta);
    let mut prior = 0.0;
    for i in 0..n {
        prior += delta[(i, 0)] * w[(i, 0)];
        grad[i] += 2.0 * w[(i, 0)];
    }
    Some((CostTerms { logdet, residual, prior }, grad))
}
