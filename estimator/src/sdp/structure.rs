//! Structured pieces of the SDP: the information matrix Σ_x⁻¹ (sparse, upper triangle), the
//! whitened prior residual w = L⁻¹(θ − μ_θ) as sparse rows, and the marginal model of a batch.
//!
//! Nothing here forms a dense (n_T·n_x)² matrix unless the problem itself is dense
//! ([`StateCovariance::Dense`], [`Prior::Dense`], [`MeasurementNoise::Dense`]).

use faer::linalg::solvers::DenseSolveCore;
use faer::{Mat, Par, Side};

use crate::error::EstimatorError;
use crate::problem::{MeasurementNoise, PerStep, Prior, Problem, SdpScaling, StateCovariance};

fn numerical(reason: String) -> EstimatorError {
    EstimatorError::Numerical { stage: "sdp".into(), reason }
}

/// Lower Cholesky factor L (L Lᵀ = m) of a symmetric positive definite matrix; `what` names the
/// matrix in the error.
pub(crate) fn cholesky_lower(m: &Mat<f64>, what: &str) -> Result<Mat<f64>, EstimatorError> {
    let llt = m
        .llt(Side::Lower)
        .map_err(|_| numerical(format!("`{what}` is not numerically positive definite (Cholesky failed)")))?;
    Ok(llt.L().to_owned())
}

/// L⁻¹ for a lower-triangular L.
pub(crate) fn lower_inverse(l: &Mat<f64>) -> Mat<f64> {
    let n = l.nrows();
    let mut x = Mat::<f64>::identity(n, n);
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(l.as_ref(), x.as_mut(), Par::Seq);
    // The exact inverse of a lower-triangular matrix is lower-triangular; clear round-off above.
    for j in 0..n {
        for i in 0..j {
            x[(i, j)] = 0.0;
        }
    }
    x
}

/// m⁻¹ for a symmetric positive definite m (through its Cholesky factor), symmetrised.
pub(crate) fn spd_inverse(m: &Mat<f64>, what: &str) -> Result<Mat<f64>, EstimatorError> {
    let llt = m
        .llt(Side::Lower)
        .map_err(|_| numerical(format!("`{what}` is not numerically positive definite (Cholesky failed)")))?;
    let inv = llt.inverse();
    let n = inv.nrows();
    Ok(Mat::from_fn(n, n, |i, j| 0.5 * (inv[(i, j)] + inv[(j, i)])))
}

/// A symmetric sparse matrix given by its upper-triangle entries (row ≤ col), each once.
#[derive(Clone, Debug, Default)]
#[allow(dead_code)] // `dim` is used by tests
pub(crate) struct SymUpper {
    pub dim: usize,
    pub entries: Vec<(usize, usize, f64)>,
}

impl SymUpper {
    /// Dense copy (tests and small problems).
    #[cfg(test)]
    pub fn to_dense(&self) -> Mat<f64> {
        let mut m = Mat::zeros(self.dim, self.dim);
        for &(r, c, v) in &self.entries {
            m[(r, c)] += v;
            if r != c {
                m[(c, r)] += v;
            }
        }
        m
    }
}

fn push_block(out: &mut Vec<(usize, usize, f64)>, r0: usize, c0: usize, m: &Mat<f64>, upper_only: bool) {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            let (r, c) = (r0 + i, c0 + j);
            if upper_only && r > c {
                continue;
            }
            let v = m[(i, j)];
            if v != 0.0 {
                out.push((r, c, v));
            }
        }
    }
}

/// The information matrix Σ_x⁻¹ over the horizon (n_T·n_x square), upper triangle.
///
/// - independent: blockdiag(Σ_x,k⁻¹);
/// - propagated: 𝒜⁻ᵀ blockdiag(Σ_x0, Σ_w,0, …)⁻¹ 𝒜⁻¹ with 𝒜⁻¹ block-bidiagonal (block row k:
///   [−A_{k−1}, I]), i.e. block-tridiagonal with diagonal Q_k + A_kᵀ Q_{k+1} A_k (last: Q_{n_T−1})
///   and off-diagonal −A_kᵀ Q_{k+1}, where Q_0 = Σ_x0⁻¹ and Q_{k+1} = Σ_w,k⁻¹;
/// - dense: the numerical inverse.
pub(crate) fn state_information(problem: &Problem) -> Result<SymUpper, EstimatorError> {
    let (n_t, n_x) = (problem.n_t(), problem.n_x());
    let dim = n_t * n_x;
    let mut entries = Vec::new();
    match &problem.state_covariance {
        StateCovariance::Independent { blocks } => {
            let inv = per_step_inverse(blocks, "state_covariance.blocks")?;
            for k in 0..n_t {
                push_block(&mut entries, k * n_x, k * n_x, inv.at(k), true);
            }
        }
        StateCovariance::Propagated { transition, initial, process_noise } => {
            let q0 = spd_inverse(initial, "state_covariance.initial")?;
            let qw = per_step_inverse(process_noise, "state_covariance.process_noise")?;
            // Q_k: k = 0 → Σ_x0⁻¹; k ≥ 1 → Σ_w,k−1⁻¹.
            let q = |k: usize| -> &Mat<f64> { if k == 0 { &q0 } else { qw.at(k - 1) } };
            for k in 0..n_t {
                let mut diag = q(k).clone();
                if k + 1 < n_t {
                    let a = transition.at(k);
                    let qn = q(k + 1);
                    let qa = qn * a; // Q_{k+1} A_k
                    diag += a.transpose() * &qa;
                    // block (k, k+1) = −A_kᵀ Q_{k+1} = −(Q_{k+1} A_k)ᵀ
                    let off = Mat::from_fn(n_x, n_x, |i, j| -qa[(j, i)]);
                    push_block(&mut entries, k * n_x, (k + 1) * n_x, &off, false);
                }
                let diag = Mat::from_fn(n_x, n_x, |i, j| 0.5 * (diag[(i, j)] + diag[(j, i)]));
                push_block(&mut entries, k * n_x, k * n_x, &diag, true);
            }
        }
        StateCovariance::Dense(m) => {
            let inv = spd_inverse(m, "state_covariance")?;
            push_block(&mut entries, 0, 0, &inv, true);
        }
    }
    Ok(SymUpper { dim, entries })
}

fn per_step_inverse(ps: &PerStep<Mat<f64>>, what: &str) -> Result<PerStep<Mat<f64>>, EstimatorError> {
    Ok(match ps {
        PerStep::Constant(m) => PerStep::Constant(spd_inverse(m, what)?),
        PerStep::Varying(v) => PerStep::Varying(
            v.iter().enumerate().map(|(k, m)| spd_inverse(m, &format!("{what}[{k}]"))).collect::<Result<_, _>>()?,
        ),
    })
}

/// The whitened prior residual w = W(θ − μ_θ), WᵀW = Σ_θ⁻¹, as sparse rows over θ:
/// row r is `(Σ_j coef_j θ_j) + offset_r`.
#[derive(Clone, Debug, Default)]
pub(crate) struct Whitening {
    pub rows: Vec<Vec<(usize, f64)>>,
    pub offset: Vec<f64>,
}

impl Whitening {
    /// w at θ (tests).
    #[cfg(test)]
    pub fn apply(&self, theta: &[f64]) -> Vec<f64> {
        self.rows
            .iter()
            .zip(&self.offset)
            .map(|(row, &o)| row.iter().map(|&(j, c)| c * theta[j]).sum::<f64>() + o)
            .collect()
    }
}

/// Build the prior whitening.
///
/// - random walk: [Σ_θ0^{-1/2}(θ_0−μ_0); Σ_η,k^{-1/2}((θ_{k+1}−μ_{k+1})−(θ_k−μ_k))], with
///   Σ^{-1/2} = L⁻¹ from the Cholesky factor (sparse: 2 blocks per row block);
/// - dense: L⁻¹(θ − μ) with L the Cholesky factor of Σ_θ.
pub(crate) fn prior_whitening(problem: &Problem) -> Result<Whitening, EstimatorError> {
    let n_t = problem.n_t();
    let n_theta = problem.n_theta();
    let mut w = Whitening::default();
    match &problem.prior {
        Prior::RandomWalk { mean, initial_cov, step_cov } => {
            let l0 = lower_inverse(&cholesky_lower(initial_cov, "prior.initial_cov")?);
            let ls = match step_cov {
                PerStep::Constant(m) => PerStep::Constant(lower_inverse(&cholesky_lower(m, "prior.step_cov")?)),
                PerStep::Varying(v) => PerStep::Varying(
                    v.iter()
                        .enumerate()
                        .map(|(k, m)| Ok(lower_inverse(&cholesky_lower(m, &format!("prior.step_cov[{k}]"))?)))
                        .collect::<Result<_, EstimatorError>>()?,
                ),
            };
            for a in 0..n_theta {
                let mut row = Vec::with_capacity(a + 1);
                let mut off = 0.0;
                for b in 0..=a {
                    let c = l0[(a, b)];
                    if c != 0.0 {
                        row.push((b, c));
                        off -= c * mean[(0, b)];
                    }
                }
                w.rows.push(row);
                w.offset.push(off);
            }
            for k in 0..n_t.saturating_sub(1) {
                let l = ls.at(k);
                for a in 0..n_theta {
                    let mut row = Vec::with_capacity(2 * (a + 1));
                    let mut off = 0.0;
                    for b in 0..=a {
                        let c = l[(a, b)];
                        if c != 0.0 {
                            row.push((k * n_theta + b, -c));
                            row.push(((k + 1) * n_theta + b, c));
                            off -= c * (mean[(k + 1, b)] - mean[(k, b)]);
                        }
                    }
                    row.sort_by_key(|e| e.0);
                    w.rows.push(row);
                    w.offset.push(off);
                }
            }
        }
        Prior::Dense { mean, cov } => {
            let linv = lower_inverse(&cholesky_lower(cov, "prior.cov")?);
            let n = linv.nrows();
            for a in 0..n {
                let mut row = Vec::with_capacity(a + 1);
                let mut off = 0.0;
                for b in 0..=a {
                    let c = linv[(a, b)];
                    if c != 0.0 {
                        row.push((b, c));
                        off -= c * mean[b];
                    }
                }
                w.rows.push(row);
                w.offset.push(off);
            }
        }
    }
    Ok(w)
}

/// Per-batch data that depends on the steps before the batch: the marginal covariances at each
/// batch's first step. Computed once for all batches, in O(n_T).
pub(crate) struct BatchPlan {
    pub starts: Vec<usize>,
    pub lens: Vec<usize>,
    /// Propagated model: Cov(δx_{k0}) at each batch start.
    state_initial: Vec<Mat<f64>>,
    /// Random-walk prior: Cov(θ_{k0}) = Σ_θ0 + Σ_{j<k0} Σ_η,j at each batch start.
    prior_initial: Vec<Mat<f64>>,
}

impl BatchPlan {
    /// Consecutive batches of `batch_size` steps covering the horizon (the last one shorter).
    pub fn new(problem: &Problem, batch_size: usize) -> BatchPlan {
        let n_t = problem.n_t();
        let b = batch_size.max(1);
        let starts: Vec<usize> = (0..n_t).step_by(b).collect();
        let lens: Vec<usize> = starts.iter().map(|&s| b.min(n_t - s)).collect();
        Self::from_ranges(problem, starts, lens)
    }

    /// The single batch `start .. start + len`.
    pub fn new_range(problem: &Problem, start: usize, len: usize) -> BatchPlan {
        Self::from_ranges(problem, vec![start], vec![len])
    }

    /// Batches with the given (increasing) starts and lengths.
    fn from_ranges(problem: &Problem, starts: Vec<usize>, lens: Vec<usize>) -> BatchPlan {
        let mut state_initial = Vec::new();
        if let StateCovariance::Propagated { transition, initial, process_noise } = &problem.state_covariance {
            let mut p = initial.clone();
            let mut k = 0;
            for &s in &starts {
                while k < s {
                    let a = transition.at(k);
                    let next = a * &p * a.transpose() + process_noise.at(k);
                    p = Mat::from_fn(next.nrows(), next.ncols(), |i, j| 0.5 * (next[(i, j)] + next[(j, i)]));
                    k += 1;
                }
                state_initial.push(p.clone());
            }
        }
        let mut prior_initial = Vec::new();
        if let Prior::RandomWalk { initial_cov, step_cov, .. } = &problem.prior {
            let mut p = initial_cov.clone();
            let mut k = 0;
            for &s in &starts {
                while k < s {
                    p += step_cov.at(k);
                    k += 1;
                }
                prior_initial.push(p.clone());
            }
        }
        BatchPlan { starts, lens, state_initial, prior_initial }
    }

    pub fn len(&self) -> usize {
        self.starts.len()
    }

    /// The marginal problem of batch `i` (steps `starts[i] .. starts[i] + lens[i]`).
    pub fn problem(&self, problem: &Problem, i: usize) -> Problem {
        let (k0, len) = (self.starts[i], self.lens[i]);
        let (n_x, n_y) = (problem.n_x(), problem.n_y());
        let n_theta = problem.n_theta();
        let rows = |m: &Mat<f64>| Mat::from_fn(len, m.ncols(), |k, j| m[(k0 + k, j)]);
        let sub = |m: &Mat<f64>, block: usize| {
            Mat::from_fn(len * block, len * block, |a, b| m[(k0 * block + a, k0 * block + b)])
        };
        // transitions / step covariances of the batch: steps k0 .. k0 + len − 2
        let steps = |ps: &PerStep<Mat<f64>>| match ps {
            PerStep::Constant(m) => PerStep::Constant(m.clone()),
            PerStep::Varying(v) => PerStep::Varying(v[k0..k0 + len.saturating_sub(1)].to_vec()),
        };
        let measurement_noise = match &problem.measurement_noise {
            MeasurementNoise::Blocks(b) => MeasurementNoise::Blocks(b.slice(k0, len)),
            MeasurementNoise::Dense(m) => MeasurementNoise::Dense(sub(m, n_y)),
        };
        let state_covariance = match &problem.state_covariance {
            StateCovariance::Independent { blocks } => StateCovariance::Independent { blocks: blocks.slice(k0, len) },
            StateCovariance::Propagated { transition, process_noise, .. } => StateCovariance::Propagated {
                transition: steps(transition),
                initial: self.state_initial[i].clone(),
                process_noise: steps(process_noise),
            },
            StateCovariance::Dense(m) => StateCovariance::Dense(sub(m, n_x)),
        };
        let prior = match &problem.prior {
            Prior::RandomWalk { mean, step_cov, .. } => Prior::RandomWalk {
                mean: rows(mean),
                initial_cov: self.prior_initial[i].clone(),
                step_cov: steps(step_cov),
            },
            Prior::Dense { mean, cov } => Prior::Dense {
                mean: mean[k0 * n_theta..(k0 + len) * n_theta].to_vec(),
                cov: sub(cov, n_theta),
            },
        };
        let matrix_scale = problem.sdp_scaling.matrix_scale.as_ref().map(|m| sub(m, n_y));
        Problem {
            nominal_state: rows(&problem.nominal_state),
            measurements: rows(&problem.measurements),
            measurement_noise,
            state_covariance,
            prior,
            estimate_bias: problem.estimate_bias,
            sdp_scaling: SdpScaling { desired_snr: problem.sdp_scaling.desired_snr, matrix_scale },
        }
    }
}
