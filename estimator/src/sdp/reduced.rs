//! The reduced form of the SDP: S eliminated in closed form, leaving a second-order-cone
//! program of O(N) small cones (method note §3; issue 10).
//!
//! **When it applies**: independent state model, at most one observed output per step (the
//! separate-rows case the service runs), Σ_v diagonal over the observed measurements and no
//! matrix scale (M = I). Then the split form of the first LMI (see `assemble::assemble_with`)
//! reads S ⪰ D with D = diag(d_a), d_a = σ²_v,a + t_a, t_a ≥ ‖L_kᵀ c_a‖², and S enters the
//! program only through tr(S) and γ ≥ rᵀS⁻¹r.
//!
//! **The elimination.** For fixed D ≻ 0 (diagonal) and r,
//!
//! ```text
//! min_{S ⪰ D} tr(S) + rᵀS⁻¹r  =  tr(D) + min_{α ≥ 0} [ α + Σ_a r_a² / (d_a + α) ]
//! ```
//!
//! Proof (KKT of the convex left side): stationarity I − S⁻¹rrᵀS⁻¹ = Z ⪰ 0 with Z(S − D) = 0.
//! With s = S⁻¹r, Z ⪰ 0 needs ‖s‖ ≤ 1; if ‖s‖ < 1 then Z ≻ 0 and S = D; if ‖s‖ = 1, Z's null
//! space is span(s), so S = D + α ssᵀ (α ≥ 0), hence r = Ss = (D + αI)s and the value is
//! tr(D) + α + rᵀ(D + αI)⁻¹r with ‖(D + αI)⁻¹r‖ = 1 — the stationarity condition of the convex
//! scalar function on the right. The right side is jointly convex in (θ, b, t, α) (each
//! r_a²/(d_a + α) is quadratic-over-linear with r affine in θ, b and d affine in t, α), so the
//! whole SDP becomes
//!
//! ```text
//! minimise   Σ_a (σ²_v,a + t_a + u_a) + α + β − N
//! s.t.       ‖(t_a − 1, 2 L_kᵀ c_a)‖ ≤ t_a + 1                  (t_a ≥ c_aᵀ Σ_x,k c_a)
//!            ‖(u_a − d_a − α, 2 r_a)‖ ≤ u_a + d_a + α           (u_a ≥ r_a² / (d_a + α))
//!            ‖(β − 1, 2w)‖ ≤ β + 1,  α ≥ 0,
//! ```
//!
//! with the same optimal (θ, b, β), and S, γ recovered as S = D + α ŝŝᵀ, ŝ = (D + αI)⁻¹r
//! normalised, γ = rᵀS⁻¹r (Sherman–Morrison, O(N)). The recovered (S, γ) is a feasible point
//! of the SDP as written, whatever the solver's accuracy (S ⪰ D by construction and γ exact);
//! `tests.rs` checks the optimum against the PSD form. No N × N matrix is formed unless the
//! caller asks for S, so the stage is linear in the horizon in time and memory.

use clarabel::algebra::CscMatrix;
use clarabel::solver::SupportedConeT;
use faer::Mat;

use crate::error::EstimatorError;
use crate::problem::{MeasurementNoise, Problem, StateCovariance};

use super::assemble::{Triplets, observed_list, push_prior_cone, push_variance_cone, splits, state_cholesky};
use super::structure::prior_whitening;

/// Where the variables of the reduced program live.
#[derive(Clone, Debug)]
pub(crate) struct ReducedLayout {
    pub n_t: usize,
    pub n_x: usize,
    pub n_y: usize,
    /// (k, i) of each observed scalar measurement, time-major.
    pub observed: Vec<(usize, usize)>,
    /// Decision-vector index of b_i, per output (None: not estimated, or never observed).
    pub bias_var: Vec<Option<usize>>,
    /// σ²_v,a per observed measurement.
    pub noise_var: Vec<f64>,
    pub t_offset: usize,
    pub alpha: usize,
    pub beta: usize,
}

/// The reduced conic program, ready for Clarabel.
#[allow(non_snake_case)]
pub(crate) struct ReducedConic {
    pub P: CscMatrix<f64>,
    pub q: Vec<f64>,
    pub A: CscMatrix<f64>,
    pub b: Vec<f64>,
    pub cones: Vec<SupportedConeT<f64>>,
    /// Σ_a σ²_v,a − N, the constant of the objective.
    pub constant: f64,
    pub layout: ReducedLayout,
}

/// σ²_v,a per observed measurement when Σ_v restricted to the observed set is diagonal.
fn diagonal_noise(problem: &Problem, observed: &[(usize, usize)]) -> Option<Vec<f64>> {
    let n_y = problem.n_y();
    match &problem.measurement_noise {
        // one observed output per step (checked by `splits`): the restriction is diagonal
        MeasurementNoise::Blocks(blocks) => Some(observed.iter().map(|&(k, i)| blocks.at(k)[(i, i)]).collect()),
        MeasurementNoise::Dense(m) => {
            let idx: Vec<usize> = observed.iter().map(|&(k, i)| k * n_y + i).collect();
            for (a, &ra) in idx.iter().enumerate() {
                for &rc in &idx[a + 1..] {
                    if m[(ra, rc)] != 0.0 || m[(rc, ra)] != 0.0 {
                        return None;
                    }
                }
            }
            Some(idx.iter().map(|&r| m[(r, r)]).collect())
        }
    }
}

/// Whether the reduced form is exact for `problem` (see the module note).
pub(crate) fn applies(problem: &Problem) -> bool {
    let observed = observed_list(problem);
    !observed.is_empty()
        && problem.sdp_scaling.matrix_scale.is_none()
        && splits(problem, &observed)
        && diagonal_noise(problem, &observed).is_some()
}

/// Build the reduced program. Callers check [`applies`] first.
pub(crate) fn assemble(problem: &Problem) -> Result<ReducedConic, EstimatorError> {
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let n_theta = n_x * n_y;
    let observed = observed_list(problem);
    let n_obs = observed.len();
    let noise_var = diagonal_noise(problem, &observed)
        .ok_or_else(|| EstimatorError::SdpSetup("reduced SDP form needs a diagonal Σ_v over the observed samples".into()))?;
    let StateCovariance::Independent { blocks } = &problem.state_covariance else {
        return Err(EstimatorError::SdpSetup("reduced SDP form needs the independent state model".into()));
    };

    // ---- decision-vector layout: θ, b, t, u, α, β
    let mut next = n_t * n_theta;
    let mut bias_var = vec![None; n_y];
    if problem.estimate_bias {
        for (i, slot) in bias_var.iter_mut().enumerate() {
            if observed.iter().any(|&(_, oi)| oi == i) {
                *slot = Some(next);
                next += 1;
            }
        }
    }
    let t_offset = next;
    let u_offset = t_offset + n_obs;
    let alpha = u_offset + n_obs;
    let beta = alpha + 1;
    let n_vars = beta + 1;

    let whitening = prior_whitening(problem)?;
    let n_w = whitening.rows.len();
    let chol = state_cholesky(blocks)?;

    // ---- rows: α ≥ 0 | per measurement SOC(n_x + 2) for t_a, SOC(3) for u_a | prior SOC
    let width_t = n_x + 2;
    let base_t = 1;
    let base_u = base_t + n_obs * width_t;
    let base_p = base_u + 3 * n_obs;
    let n_rows = base_p + 2 + n_w;
    let mut a_mat = Triplets::default();
    let mut b = vec![0.0; n_rows];
    let theta_var = |k: usize, i: usize, j: usize| k * n_theta + i * n_x + j;

    a_mat.push(0, alpha, -1.0);
    for (a, &(k, i)) in observed.iter().enumerate() {
        // ‖(t_a − 1, 2 L_kᵀ c_a)‖ ≤ t_a + 1
        let t = t_offset + a;
        push_variance_cone(&mut a_mat, &mut b, base_t + a * width_t, t, chol.at(k), |j| theta_var(k, i, j));
        // ‖(u_a − δ_a, 2 r_a)‖ ≤ u_a + δ_a,  δ_a = σ²_a + t_a + α,  r_a = y − c_aᵀ x̄_k − b_i
        let (u, row0) = (u_offset + a, base_u + 3 * a);
        b[row0] = noise_var[a];
        a_mat.push(row0, u, -1.0);
        a_mat.push(row0, t, -1.0);
        a_mat.push(row0, alpha, -1.0);
        b[row0 + 1] = -noise_var[a];
        a_mat.push(row0 + 1, u, -1.0);
        a_mat.push(row0 + 1, t, 1.0);
        a_mat.push(row0 + 1, alpha, 1.0);
        b[row0 + 2] = 2.0 * problem.measurements[(k, i)];
        for j in 0..n_x {
            // kept when x̄_kj = 0 (e.g. the first position): the batches share one pattern
            a_mat.push_structural(row0 + 2, theta_var(k, i, j), 2.0 * problem.nominal_state[(k, j)]);
        }
        if let Some(bv) = bias_var[i] {
            a_mat.push(row0 + 2, bv, 2.0);
        }
    }
    // ‖(β − 1, 2w)‖ ≤ β + 1
    push_prior_cone(&mut a_mat, &mut b, base_p, beta, &whitening);

    let mut q = vec![0.0; n_vars];
    for v in &mut q[t_offset..alpha] {
        *v = 1.0;
    }
    q[alpha] = 1.0;
    q[beta] = 1.0;

    let mut cones = Vec::with_capacity(2 * n_obs + 2);
    cones.push(SupportedConeT::NonnegativeConeT(1));
    cones.extend((0..n_obs).map(|_| SupportedConeT::SecondOrderConeT(width_t)));
    cones.extend((0..n_obs).map(|_| SupportedConeT::SecondOrderConeT(3)));
    cones.push(SupportedConeT::SecondOrderConeT(2 + n_w));

    let constant = noise_var.iter().sum::<f64>() - n_obs as f64;
    Ok(ReducedConic {
        P: CscMatrix::zeros((n_vars, n_vars)),
        q,
        A: a_mat.into_csc(n_rows, n_vars),
        b,
        cones,
        constant,
        layout: ReducedLayout { n_t, n_x, n_y, observed, bias_var, noise_var, t_offset, alpha, beta },
    })
}

/// S and γ recovered from a solution of the reduced program: S = D + α ŝŝᵀ.
pub(crate) struct Recovered {
    /// d_a = σ²_a + max(t_a, c_aᵀ Σ_x,k c_a): S's diagonal part (S ⪰ Σ_y's diagonal exactly).
    pub d: Vec<f64>,
    pub alpha: f64,
    /// ŝ (unit vector, or zero when α = 0).
    pub s_hat: Vec<f64>,
    /// γ = rᵀS⁻¹r.
    pub gamma: f64,
}

impl Recovered {
    /// tr(S).
    pub fn trace(&self) -> f64 {
        self.d.iter().sum::<f64>() + self.alpha
    }

    /// S as a dense N × N matrix (diagnostics and tests; O(N²)).
    pub fn s_matrix(&self) -> Mat<f64> {
        let n = self.d.len();
        Mat::from_fn(n, n, |a, c| self.alpha * self.s_hat[a] * self.s_hat[c] + if a == c { self.d[a] } else { 0.0 })
    }
}

/// Recover (S, γ) at the solver's x; `theta` and `bias` are the solution's θ and b.
pub(crate) fn recover(problem: &Problem, layout: &ReducedLayout, x: &[f64], theta: &[f64], bias: &[f64]) -> Recovered {
    let (n_x, n_y) = (layout.n_x, layout.n_y);
    let n_theta = n_x * n_y;
    let StateCovariance::Independent { blocks } = &problem.state_covariance else { unreachable!("checked by applies") };
    let n = layout.observed.len();
    let mut d = Vec::with_capacity(n);
    let mut r = Vec::with_capacity(n);
    for (a, &(k, i)) in layout.observed.iter().enumerate() {
        let c = &theta[k * n_theta + i * n_x..k * n_theta + (i + 1) * n_x];
        let sx = blocks.at(k);
        let mut q = 0.0;
        for j in 0..n_x {
            for l in 0..n_x {
                q += c[j] * sx[(j, l)] * c[l];
            }
        }
        d.push(layout.noise_var[a] + x[layout.t_offset + a].max(q));
        let pred: f64 = (0..n_x).map(|j| c[j] * problem.nominal_state[(k, j)]).sum();
        r.push(problem.measurements[(k, i)] - pred - bias[i]);
    }
    let alpha = x[layout.alpha].max(0.0);
    let mut s_hat: Vec<f64> = r.iter().zip(&d).map(|(ra, da)| ra / (da + alpha)).collect();
    let norm = s_hat.iter().map(|v| v * v).sum::<f64>().sqrt();
    if alpha > 0.0 && norm > 0.0 {
        s_hat.iter_mut().for_each(|v| *v /= norm);
    } else {
        s_hat.iter_mut().for_each(|v| *v = 0.0);
    }
    // γ = rᵀD⁻¹r − α (ŝᵀD⁻¹r)² / (1 + α ŝᵀD⁻¹ŝ)
    let rdr: f64 = r.iter().zip(&d).map(|(ra, da)| ra * ra / da).sum();
    let sdr: f64 = s_hat.iter().zip(&r).zip(&d).map(|((s, ra), da)| s * ra / da).sum();
    let sds: f64 = s_hat.iter().zip(&d).map(|(s, da)| s * s / da).sum();
    let gamma = rdr - alpha * sdr * sdr / (1.0 + alpha * sds);
    Recovered { d, alpha, s_hat, gamma }
}
