//! Laplace posterior at the optimum and the smoothed reconstruction.
//!
//! **Laplace factor.** J = −2 log p(θ, b | y) + const, so near the optimum ẑ
//! p(z | y) ∝ exp(−½ J(z)) ≈ exp(−¼ (z − ẑ)ᵀ H (z − ẑ)) with H = ∇²J(ẑ): the Laplace covariance
//! is **Cov(z | y) ≈ 2·H⁻¹** (not H⁻¹). The bias has a flat prior.
//!
//! Hessians: the exact block-tridiagonal H for the independent model with a random-walk prior
//! (the diagonal blocks of H⁻¹ by an O(n_T) backward recursion, the bias border through its
//! Schur complement); otherwise a dense H by central differences of the analytic gradient when
//! n_decision ≤ 1500.

use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, Side};

use crate::cost::CostModel;
use crate::problem::Problem;

/// Largest decision vector for which the dense (finite-difference) Hessian is formed.
pub const DENSE_LAPLACE_MAX: usize = 1500;

/// Smoothed state E[x_k | y, θ] (n_T × n_x) and the diagonal-block covariances Cov[x_k | y, θ].
///
/// Independent model: per step, x̄_k + Σ_x,k C_kᵀ S_k⁻¹ e_k; propagated: RTS smoother;
/// dense Σ_x: the dense Gaussian conditional. `None` when Σ_y(θ) is not positive definite.
pub fn smoothed_states(problem: &Problem, z: &[f64]) -> Option<(Mat<f64>, Vec<Mat<f64>>)> {
    let model = CostModel::new(problem).ok()?;
    model.smoothed_states(z)
}

/// Error bars from the Laplace approximation (Hessian of J at the optimum).
#[derive(Clone, Debug, PartialEq)]
pub struct Posterior {
    /// Standard deviation of each θ entry, n_T × n_θ.
    pub theta_std: Mat<f64>,
    /// Standard deviation of C_k x̄_k + b, n_T × n_y.
    pub predicted_std: Mat<f64>,
    /// Standard deviation of C_k E[x_k|y] + b (θ and state uncertainty), n_T × n_y.
    pub smoothed_std: Mat<f64>,
}

/// Selected blocks of H⁻¹ at z and log det H (row-major blocks: `diag` n_T·n_θ², `cross`
/// n_T·n_θ·n_b, `corner` n_b², n_b = n_y with a bias, else 0).
pub(crate) struct InverseBlocks {
    pub diag: Vec<f64>,
    pub cross: Vec<f64>,
    pub corner: Vec<f64>,
    pub logdet: f64,
}

/// The blocks of H⁻¹ needed for error bars, and log det H; `Err(reason)` when H is not PD or
/// the problem is too large for the dense path.
pub(crate) fn inverse_blocks(model: &CostModel, z: &[f64]) -> Result<InverseBlocks, String> {
    let p = model.problem();
    if model.has_block_hessian() {
        let h = model.block_hessian(z).ok_or("Σ_y(θ) is not positive definite at the estimate")?;
        let fac = h.factor(0.0).ok_or(
            "the Hessian of J is not positive definite at the estimate (not a strict local minimum): no Laplace error bars",
        )?;
        let logdet = fac.logdet();
        let (diag, cross, corner) = fac.marginal_blocks();
        return Ok(InverseBlocks { diag, cross, corner, logdet });
    }
    let n = model.n_decision();
    if n > DENSE_LAPLACE_MAX {
        return Err(format!(
            "{n} decision variables: too large for the dense Laplace path (limit {DENSE_LAPLACE_MAX}); \
             the O(n_T) posterior needs the independent covariance model with a random-walk prior"
        ));
    }
    let mut hm = Mat::<f64>::zeros(n, n);
    let mut zp = z.to_vec();
    let (mut gp, mut gm) = (vec![0.0; n], vec![0.0; n]);
    for j in 0..n {
        let h = 6e-6 * z[j].abs().max(1.0);
        zp[j] = z[j] + h;
        model.cost_grad(&zp, &mut gp).ok_or("J is +∞ next to the estimate")?;
        zp[j] = z[j] - h;
        model.cost_grad(&zp, &mut gm).ok_or("J is +∞ next to the estimate")?;
        zp[j] = z[j];
        for i in 0..n {
            hm[(i, j)] = (gp[i] - gm[i]) / (2.0 * h);
        }
    }
    let hm = Mat::from_fn(n, n, |i, j| 0.5 * (hm[(i, j)] + hm[(j, i)]));
    let llt = hm.llt(Side::Lower).map_err(|_| {
        "the Hessian of J is not positive definite at the estimate (not a strict local minimum): no Laplace error bars"
            .to_string()
    })?;
    let l = llt.L();
    let logdet = (0..n).map(|i| 2.0 * l[(i, i)].ln()).sum();
    let inv = llt.inverse();
    let (n_t, nb) = (p.n_t(), p.n_theta());
    let ne = n - n_t * nb;
    let mut diag = vec![0.0; n_t * nb * nb];
    let mut cross = vec![0.0; n_t * nb * ne];
    let mut corner = vec![0.0; ne * ne];
    for k in 0..n_t {
        for a in 0..nb {
            for b in 0..nb {
                diag[k * nb * nb + a * nb + b] = inv[(k * nb + a, k * nb + b)];
            }
            for c in 0..ne {
                cross[(k * nb + a) * ne + c] = inv[(k * nb + a, n_t * nb + c)];
            }
        }
    }
    for a in 0..ne {
        for b in 0..ne {
            corner[a * ne + b] = inv[(n_t * nb + a, n_t * nb + b)];
        }
    }
    Ok(InverseBlocks { diag, cross, corner, logdet })
}

/// The Laplace posterior at `z`; `Err(reason)` when it cannot be formed (Hessian not PD,
/// problem too large for the dense path).
///
/// Cov(z | y) ≈ 2 H⁻¹. `theta_std` is the square root of its diagonal; `predicted_std` is the
/// standard deviation of C_k x̄_k + b under that covariance (C_k and b uncertain, x̄_k fixed);
/// `smoothed_std` that of C_k m_k + b with m_k = E[x_k | y, θ̂] held fixed, plus the smoothed
/// state's own spread C_k Cov[x_k | y, θ̂] C_kᵀ.
pub fn laplace(problem: &Problem, z: &[f64]) -> Result<Posterior, String> {
    let model = CostModel::new(problem).map_err(|e| e.to_string())?;
    laplace_model(&model, z)
}

/// [`laplace`] with a prepared [`CostModel`].
pub fn laplace_model(model: &CostModel, z: &[f64]) -> Result<Posterior, String> {
    let p = model.problem();
    if z.len() != p.n_decision() {
        return Err(format!("z has {} entries, expected n_decision = {}", z.len(), p.n_decision()));
    }
    let (n_t, n_x, n_y) = (p.n_t(), p.n_x(), p.n_y());
    let nb = n_x * n_y;
    let (means, covs) = model.smoothed_states(z).ok_or("Σ_y(θ) is not positive definite at the estimate")?;
    let inv = inverse_blocks(model, z)?;
    let ne = if p.estimate_bias { n_y } else { 0 };
    let theta_std = Mat::from_fn(n_t, nb, |k, a| (2.0 * inv.diag[k * nb * nb + a * nb + a]).max(0.0).sqrt());
    // Var(c_iᵀ x + b_i) under Cov = 2 H⁻¹ for a fixed vector x.
    let var = |k: usize, i: usize, x: &dyn Fn(usize) -> f64| -> f64 {
        let blk = &inv.diag[k * nb * nb..(k + 1) * nb * nb];
        let mut v = 0.0;
        for j in 0..n_x {
            for l in 0..n_x {
                v += x(j) * x(l) * blk[(i * n_x + j) * nb + i * n_x + l];
            }
        }
        if ne > 0 {
            for j in 0..n_x {
                v += 2.0 * x(j) * inv.cross[(k * nb + i * n_x + j) * ne + i];
            }
            v += inv.corner[i * ne + i];
        }
        2.0 * v
    };
    let predicted_std = Mat::from_fn(n_t, n_y, |k, i| var(k, i, &|j| p.nominal_state[(k, j)]).max(0.0).sqrt());
    let smoothed_std = Mat::from_fn(n_t, n_y, |k, i| {
        let mut v = var(k, i, &|j| means[(k, j)]);
        // + c_iᵀ P_k c_i.
        for j in 0..n_x {
            for l in 0..n_x {
                v += z[k * nb + i * n_x + j] * covs[k][(j, l)] * z[k * nb + i * n_x + l];
            }
        }
        v.max(0.0).sqrt()
    });
    Ok(Posterior { theta_std, predicted_std, smoothed_std })
}
