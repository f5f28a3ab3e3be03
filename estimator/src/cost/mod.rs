//! The exact MAP cost J(θ, b) and its analytic gradient.
//!
//! ```text
//! J(z) = log det Σ_y(θ) + ‖y − C(θ) x̄ − b‖²_{Σ_y(θ)⁻¹} + ‖θ − μ_θ‖²_{Σ_θ⁻¹},   z = [θ; b],
//! ```
//!
//! with missing (NaN) measurements left out of the likelihood. [`CostModel::new`] picks the
//! evaluator of the data term:
//!
//! - [`Evaluator::Independent`] (Σ_x block-diagonal, Σ_v in blocks): Σ_y is block-diagonal, and
//!   per step, with O_k the observed outputs, S_k = C_k,O Σ_x,k C_k,Oᵀ + Σ_v,k[O,O],
//!   e_k = y_k,O − C_k,O x̄_k − b_O, the term is log det S_k + e_kᵀ S_k⁻¹ e_k. Gradient
//!   ∂/∂C_k,O = 2 (S_k⁻¹ − α αᵀ) C_k,O Σ_x,k − 2 α x̄_kᵀ, α = S_k⁻¹ e_k; ∂/∂b_O = −2 α. O(n_T).
//!   The per-step Hessian blocks are analytic too ([`CostModel::block_hessian`]).
//! - [`Evaluator::Propagated`] (Σ_x = 𝒜 Σ_wx 𝒜ᵀ, Σ_v in blocks): a Kalman filter on the state
//!   deviation δx gives the prediction-error decomposition J_data = Σ_k log det S_k + e_kᵀ S_k⁻¹ e_k
//!   (innovations e_k, missing outputs skipped). The gradient is exact by Fisher's identity,
//!   ∂J_data/∂C_k,O = −2 R⁻¹ [(y − b − C m_k) m_kᵀ − C P_k] and ∂J_data/∂b_O = −2 Σ_k R⁻¹ (y − b − C m_k),
//!   R = Σ_v,k[O,O], with m_k, P_k the RTS-smoothed mean and covariance of x_k. O(n_T n_x³).
//! - [`Evaluator::Dense`] otherwise: the dense reference of [`dense`], formed once in `new`.
//!
//! The prior term is O(n_T) for a random walk (first differences) and O(n²) for a dense prior
//! (Cholesky factor computed once). All constant covariances are factorised in `new`.

use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

use crate::error::EstimatorError;
use crate::problem::{MeasurementNoise, PerStep, Prior, Problem, StateCovariance};
use crate::result::{CostTerms, Evaluator};

pub mod blocktri;
pub mod dense;
pub(crate) mod small;

pub use blocktri::{BlockFactor, BlockHessian};
use small::{chol_inverse, chol_logdet, chol_solve, cholesky, forward, symmetrize, to_row_major};

/// Per-step matrices stored row-major: one (constant) or one per step.
struct Stored(Vec<Vec<f64>>);

impl Stored {
    fn from(ps: &PerStep<Mat<f64>>) -> Stored {
        Stored(match ps {
            PerStep::Constant(m) => vec![to_row_major(m)],
            PerStep::Varying(v) => v.iter().map(to_row_major).collect(),
        })
    }
    #[inline]
    fn at(&self, k: usize) -> &[f64] {
        if self.0.len() == 1 { &self.0[0] } else { &self.0[k] }
    }
}

enum DataModel {
    Independent { sx: Stored, sv: Stored },
    Propagated { a: Stored, sx0: Vec<f64>, sw: Stored, sv: Stored },
    Dense(dense::DenseData),
}

enum PriorModel {
    RandomWalk {
        mean: Vec<f64>,
        /// Σ_θ0⁻¹.
        inv0: Vec<f64>,
        /// Σ_η,k⁻¹ (one, or one per step).
        inv_step: Stored,
        logdet: f64,
    },
    Dense {
        mean: Vec<f64>,
        llt: faer::linalg::solvers::Llt<f64>,
        logdet: f64,
    },
}

/// Scratch buffers for one step of the per-step evaluators (allocated once per evaluation).
struct StepWs {
    obs: Vec<usize>,
    co: Vec<f64>,
    f: Vec<f64>,
    s: Vec<f64>,
    sinv: Vec<f64>,
    e: Vec<f64>,
    alpha: Vec<f64>,
    col: Vec<f64>,
    w: Vec<f64>,
    // Hessian directions.
    u: Vec<f64>,
    v: Vec<f64>,
    dalpha: Vec<f64>,
    dw: Vec<f64>,
    dg: Vec<f64>,
}

impl StepWs {
    fn new(n_x: usize, n_y: usize) -> StepWs {
        let z = |n: usize| vec![0.0; n.max(1)];
        StepWs {
            obs: Vec::with_capacity(n_y),
            co: z(n_y * n_x),
            f: z(n_y * n_x),
            s: z(n_y * n_y),
            sinv: z(n_y * n_y),
            e: z(n_y),
            alpha: z(n_y),
            col: z(n_y.max(n_x)),
            w: z(n_y * n_y),
            u: z(n_y),
            v: z(n_y),
            dalpha: z(n_y),
            dw: z(n_y * n_y),
            dg: z(n_y * n_x),
        }
    }
}

/// J and ∇J for one problem, using the fastest structured evaluator the problem allows.
pub struct CostModel<'a> {
    problem: &'a Problem,
    data: DataModel,
    prior: PriorModel,
    n_t: usize,
    n_x: usize,
    n_y: usize,
    /// Row-major x̄ (n_T·n_x) and y (n_T·n_y, NaN = missing).
    xbar: Vec<f64>,
    y: Vec<f64>,
}

fn numerical(reason: String) -> EstimatorError {
    EstimatorError::Numerical { stage: "cost".into(), reason }
}

fn invert_spd(m: &[f64], n: usize, field: &str) -> Result<(Vec<f64>, f64), EstimatorError> {
    let mut l = m.to_vec();
    if !cholesky(&mut l, n) {
        return Err(numerical(format!("`{field}` is not numerically positive definite")));
    }
    let mut inv = vec![0.0; n * n];
    let mut col = vec![0.0; n];
    chol_inverse(&l, n, &mut inv, &mut col);
    Ok((inv, chol_logdet(&l, n)))
}

impl<'a> CostModel<'a> {
    /// Prepare the evaluator (factorisations of the constant covariances happen here).
    pub fn new(problem: &'a Problem) -> Result<Self, EstimatorError> {
        let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
        let n_th = n_x * n_y;
        let data = match (&problem.state_covariance, &problem.measurement_noise) {
            (StateCovariance::Independent { blocks }, MeasurementNoise::Blocks(sv)) => {
                DataModel::Independent { sx: Stored::from(blocks), sv: Stored::from(sv) }
            }
            (StateCovariance::Propagated { transition, initial, process_noise }, MeasurementNoise::Blocks(sv)) => {
                DataModel::Propagated {
                    a: Stored::from(transition),
                    sx0: to_row_major(initial),
                    sw: Stored::from(process_noise),
                    sv: Stored::from(sv),
                }
            }
            _ => DataModel::Dense(dense::DenseData::new(problem)),
        };
        let prior = match &problem.prior {
            Prior::RandomWalk { mean, initial_cov, step_cov } => {
                let (inv0, mut logdet) = invert_spd(&to_row_major(initial_cov), n_th, "prior.initial_cov")?;
                let stored = Stored::from(step_cov);
                let mut invs = Vec::with_capacity(stored.0.len());
                for m in &stored.0 {
                    let (inv, ld) = invert_spd(m, n_th, "prior.step_cov")?;
                    invs.push(inv);
                    let _ = ld;
                }
                // log det Σ_θ = log det Σ_θ0 + Σ_k log det Σ_η,k (𝒟 is unit triangular).
                for k in 0..n_t.saturating_sub(1) {
                    let m = stored.at(k);
                    let mut l = m.to_vec();
                    cholesky(&mut l, n_th);
                    logdet += chol_logdet(&l, n_th);
                    if stored.0.len() == 1 {
                        logdet += (n_t - 2) as f64 * chol_logdet(&l, n_th);
                        break;
                    }
                }
                let _ = mean;
                PriorModel::RandomWalk { mean: problem.prior.mean_vector(), inv0, inv_step: Stored(invs), logdet }
            }
            Prior::Dense { mean, cov } => {
                let llt = cov
                    .llt(Side::Lower)
                    .map_err(|_| numerical("`prior.cov` is not numerically positive definite".into()))?;
                let l = llt.L();
                let mut logdet = 0.0;
                for i in 0..l.nrows() {
                    logdet += 2.0 * l[(i, i)].ln();
                }
                PriorModel::Dense { mean: mean.clone(), llt, logdet }
            }
        };
        Ok(CostModel {
            problem,
            data,
            prior,
            n_t,
            n_x,
            n_y,
            xbar: to_row_major(&problem.nominal_state),
            y: to_row_major(&problem.measurements),
        })
    }
    /// The problem this model evaluates.
    pub fn problem(&self) -> &Problem {
        self.problem
    }
    /// Which data-term evaluator is used.
    pub fn evaluator(&self) -> Evaluator {
        match self.data {
            DataModel::Independent { .. } => Evaluator::Independent,
            DataModel::Propagated { .. } => Evaluator::Propagated,
            DataModel::Dense(_) => Evaluator::Dense,
        }
    }
    /// Length of z = [θ; b].
    pub fn n_decision(&self) -> usize {
        self.problem.n_decision()
    }
    /// J(z), z = [θ; b]. `None` when Σ_y(θ) is not positive definite (J = +∞).
    pub fn cost(&self, z: &[f64]) -> Option<f64> {
        self.eval(z, None).map(|t| t.total())
    }
    /// J(z) and ∇J(z) written into `grad` (len n_decision). `None` as for [`CostModel::cost`].
    pub fn cost_grad(&self, z: &[f64], grad: &mut [f64]) -> Option<f64> {
        self.eval(z, Some(grad)).map(|t| t.total())
    }
    /// The three terms of J.
    pub fn terms(&self, z: &[f64]) -> Option<CostTerms> {
        self.eval(z, None)
    }

    /// log det Σ_θ of the prior covariance (a constant; used by the evidence).
    pub fn prior_logdet(&self) -> f64 {
        match &self.prior {
            PriorModel::RandomWalk { logdet, .. } | PriorModel::Dense { logdet, .. } => *logdet,
        }
    }

    fn bias<'z>(&self, z: &'z [f64]) -> Option<&'z [f64]> {
        let n = self.n_t * self.n_x * self.n_y;
        self.problem.estimate_bias.then(|| &z[n..n + self.n_y])
    }

    fn eval(&self, z: &[f64], mut grad: Option<&mut [f64]>) -> Option<CostTerms> {
        assert_eq!(z.len(), self.n_decision(), "z must have n_decision entries");
        if let Some(g) = grad.as_deref_mut() {
            assert_eq!(g.len(), z.len(), "grad must have n_decision entries");
            g.fill(0.0);
        }
        let (logdet, residual) = match &self.data {
            DataModel::Independent { sx, sv } => self.independent(z, sx, sv, grad.as_deref_mut())?,
            DataModel::Propagated { .. } => self.propagated(z, grad.as_deref_mut(), None)?,
            DataModel::Dense(d) => d.eval(z, grad.as_deref_mut())?,
        };
        let prior = self.prior_term(z, grad)?;
        if !(logdet.is_finite() && residual.is_finite() && prior.is_finite()) {
            return None;
        }
        Some(CostTerms { logdet, residual, prior })
    }

    fn prior_term(&self, z: &[f64], grad: Option<&mut [f64]>) -> Option<f64> {
        let (n_t, n_th) = (self.n_t, self.n_x * self.n_y);
        match &self.prior {
            PriorModel::RandomWalk { mean, inv0, inv_step, .. } => {
                let mut d = vec![0.0; n_th];
                let mut qd = vec![0.0; n_th];
                for i in 0..n_th {
                    d[i] = z[i] - mean[i];
                }
                small::matmul(inv0, &d, n_th, n_th, 1, &mut qd);
                let mut total: f64 = d.iter().zip(&qd).map(|(a, b)| a * b).sum();
                let mut grad = grad;
                if let Some(g) = grad.as_deref_mut() {
                    for i in 0..n_th {
                        g[i] += 2.0 * qd[i];
                    }
                }
                for k in 0..n_t.saturating_sub(1) {
                    let (a, b) = (k * n_th, (k + 1) * n_th);
                    for i in 0..n_th {
                        d[i] = (z[b + i] - mean[b + i]) - (z[a + i] - mean[a + i]);
                    }
                    small::matmul(inv_step.at(k), &d, n_th, n_th, 1, &mut qd);
                    for i in 0..n_th {
                        total += d[i] * qd[i];
                    }
                    if let Some(g) = grad.as_deref_mut() {
                        for i in 0..n_th {
                            g[b + i] += 2.0 * qd[i];
                            g[a + i] -= 2.0 * qd[i];
                        }
                    }
                }
                Some(total)
            }
            PriorModel::Dense { mean, llt, .. } => {
                let n = n_t * n_th;
                let delta = Mat::from_fn(n, 1, |i, _| z[i] - mean[i]);
                let w = llt.solve(&delta);
                let mut total = 0.0;
                for i in 0..n {
                    total += delta[(i, 0)] * w[(i, 0)];
                }
                if let Some(g) = grad {
                    for i in 0..n {
                        g[i] += 2.0 * w[(i, 0)];
                    }
                }
                Some(total)
            }
        }
    }

    /// Fill `ws` for step k of the independent model: observed set, C_O, F = C_O Σ_x, the
    /// Cholesky factor of S, e and α = S⁻¹ e. Returns (log det S, eᵀ S⁻¹ e).
    #[inline]
    fn indep_step(&self, ws: &mut StepWs, k: usize, z: &[f64], bias: Option<&[f64]>, sx: &[f64], sv: &[f64]) -> Option<(f64, f64)> {
        let (n_x, n_y) = (self.n_x, self.n_y);
        let n_th = n_x * n_y;
        let c = &z[k * n_th..(k + 1) * n_th];
        let xbar = &self.xbar[k * n_x..(k + 1) * n_x];
        let y = &self.y[k * n_y..(k + 1) * n_y];
        ws.obs.clear();
        for i in 0..n_y {
            if y[i].is_finite() {
                ws.obs.push(i);
            }
        }
        let m = ws.obs.len();
        if m == 0 {
            return Some((0.0, 0.0));
        }
        for (r, &i) in ws.obs.iter().enumerate() {
            ws.co[r * n_x..(r + 1) * n_x].copy_from_slice(&c[i * n_x..(i + 1) * n_x]);
        }
        small::matmul(&ws.co, sx, m, n_x, n_x, &mut ws.f);
        for r in 0..m {
            for q in 0..=r {
                let mut s = sv[ws.obs[r] * n_y + ws.obs[q]];
                for j in 0..n_x {
                    s += ws.f[r * n_x + j] * ws.co[q * n_x + j];
                }
                ws.s[r * m + q] = s;
            }
        }
        if !cholesky(&mut ws.s[..m * m], m) {
            return None;
        }
        let logdet = chol_logdet(&ws.s, m);
        for r in 0..m {
            let i = ws.obs[r];
            let mut s = y[i] - bias.map_or(0.0, |b| b[i]);
            for j in 0..n_x {
                s -= ws.co[r * n_x + j] * xbar[j];
            }
            ws.e[r] = s;
            ws.alpha[r] = s;
        }
        chol_solve(&ws.s, m, &mut ws.alpha[..m]);
        let mut resid = 0.0;
        for r in 0..m {
            resid += ws.e[r] * ws.alpha[r];
        }
        Some((logdet, resid))
    }

    /// After [`Self::indep_step`]: S⁻¹ into `ws.sinv` and W = S⁻¹ − α αᵀ into `ws.w`.
    #[inline]
    fn indep_w(ws: &mut StepWs) {
        let m = ws.obs.len();
        chol_inverse(&ws.s, m, &mut ws.sinv, &mut ws.col);
        for r in 0..m {
            for q in 0..m {
                ws.w[r * m + q] = ws.sinv[r * m + q] - ws.alpha[r] * ws.alpha[q];
            }
        }
    }

    fn independent(&self, z: &[f64], sx: &Stored, sv: &Stored, mut grad: Option<&mut [f64]>) -> Option<(f64, f64)> {
        let (n_t, n_x, n_y) = (self.n_t, self.n_x, self.n_y);
        let n_th = n_x * n_y;
        let bias = self.bias(z);
        let mut ws = StepWs::new(n_x, n_y);
        let (mut logdet, mut resid) = (0.0, 0.0);
        for k in 0..n_t {
            let (ld, rs) = self.indep_step(&mut ws, k, z, bias, sx.at(k), sv.at(k))?;
            logdet += ld;
            resid += rs;
            let m = ws.obs.len();
            if m == 0 {
                continue;
            }
            if let Some(g) = grad.as_deref_mut() {
                Self::indep_w(&mut ws);
                let xbar = &self.xbar[k * n_x..(k + 1) * n_x];
                for r in 0..m {
                    let row = k * n_th + ws.obs[r] * n_x;
                    for j in 0..n_x {
                        let mut s = 0.0;
                        for q in 0..m {
                            s += ws.w[r * m + q] * ws.f[q * n_x + j];
                        }
                        g[row + j] += 2.0 * s - 2.0 * ws.alpha[r] * xbar[j];
                    }
                }
                if bias.is_some() {
                    for r in 0..m {
                        g[n_t * n_th + ws.obs[r]] -= 2.0 * ws.alpha[r];
                    }
                }
            }
        }
        Some((logdet, resid))
    }

    /// Kalman filter on δx (prediction-error decomposition) and, when `grad` or `smooth` is
    /// given, the RTS smoother with the Fisher-identity gradient. `smooth` receives the smoothed
    /// full-state means (n_T·n_x, x̄ added) and covariances (n_T·n_x²).
    fn propagated(
        &self,
        z: &[f64],
        mut grad: Option<&mut [f64]>,
        smooth: Option<&mut (Vec<f64>, Vec<f64>)>,
    ) -> Option<(f64, f64)> {
        let DataModel::Propagated { a, sx0, sw, sv } = &self.data else { unreachable!() };
        let (n_t, n_x, n_y) = (self.n_t, self.n_x, self.n_y);
        let (n_th, x2) = (n_x * n_y, n_x * n_x);
        let bias = self.bias(z);
        let store = grad.is_some() || smooth.is_some();
        let cap = if store { n_t } else { 1 };
        // Predicted and filtered moments (all steps when smoothing, else a rolling slot).
        let mut ap = vec![0.0; cap * n_x];
        let mut pp = vec![0.0; cap * x2];
        let mut af = vec![0.0; cap * n_x];
        let mut pf = vec![0.0; cap * x2];
        let mut ws = StepWs::new(n_x, n_y);
        let mut pc = vec![0.0; n_x * n_y];
        let mut kg = vec![0.0; n_x * n_y];
        let mut ikc = vec![0.0; x2];
        let mut t1 = vec![0.0; x2];
        let mut t2 = vec![0.0; x2];
        let mut a_cur = vec![0.0; n_x];
        let mut p_cur = sx0.clone();
        let (mut logdet, mut resid) = (0.0, 0.0);
        for k in 0..n_t {
            let slot = if store { k } else { 0 };
            ap[slot * n_x..(slot + 1) * n_x].copy_from_slice(&a_cur);
            pp[slot * x2..(slot + 1) * x2].copy_from_slice(&p_cur);
            let c = &z[k * n_th..(k + 1) * n_th];
            let xbar = &self.xbar[k * n_x..(k + 1) * n_x];
            let y = &self.y[k * n_y..(k + 1) * n_y];
            let svk = sv.at(k);
            ws.obs.clear();
            for i in 0..n_y {
                if y[i].is_finite() {
                    ws.obs.push(i);
                }
            }
            let m = ws.obs.len();
            if m > 0 {
                for (r, &i) in ws.obs.iter().enumerate() {
                    ws.co[r * n_x..(r + 1) * n_x].copy_from_slice(&c[i * n_x..(i + 1) * n_x]);
                }
                // PC = P C_Oᵀ (n_x × m); S = C_O PC + R.
                small::matmul_nt(&p_cur, &ws.co, n_x, n_x, m, &mut pc);
                for r in 0..m {
                    for q in 0..m {
                        let mut s = svk[ws.obs[r] * n_y + ws.obs[q]];
                        for j in 0..n_x {
                            s += ws.co[r * n_x + j] * pc[j * m + q];
                        }
                        ws.s[r * m + q] = s;
                    }
                }
                symmetrize(&mut ws.s, m);
                if !cholesky(&mut ws.s[..m * m], m) {
                    return None;
                }
                logdet += chol_logdet(&ws.s, m);
                for r in 0..m {
                    let i = ws.obs[r];
                    let mut s = y[i] - bias.map_or(0.0, |b| b[i]);
                    for j in 0..n_x {
                        s -= ws.co[r * n_x + j] * (xbar[j] + a_cur[j]);
                    }
                    ws.e[r] = s;
                    ws.alpha[r] = s;
                }
                chol_solve(&ws.s, m, &mut ws.alpha[..m]);
                for r in 0..m {
                    resid += ws.e[r] * ws.alpha[r];
                }
                // K = PC S⁻¹: row i of K solves S kᵢ = PC[i, :]ᵀ.
                for i in 0..n_x {
                    let row = &mut kg[i * m..(i + 1) * m];
                    row.copy_from_slice(&pc[i * m..(i + 1) * m]);
                    chol_solve(&ws.s, m, row);
                }
                for i in 0..n_x {
                    let mut s = 0.0;
                    for r in 0..m {
                        s += kg[i * m + r] * ws.e[r];
                    }
                    a_cur[i] += s;
                }
                // Joseph form: P ← (I − K C) P (I − K C)ᵀ + K R Kᵀ.
                for i in 0..n_x {
                    for j in 0..n_x {
                        let mut s = if i == j { 1.0 } else { 0.0 };
                        for r in 0..m {
                            s -= kg[i * m + r] * ws.co[r * n_x + j];
                        }
                        ikc[i * n_x + j] = s;
                    }
                }
                small::matmul(&ikc, &p_cur, n_x, n_x, n_x, &mut t1);
                small::matmul_nt(&t1, &ikc, n_x, n_x, n_x, &mut t2);
                for i in 0..n_x {
                    for j in 0..n_x {
                        let mut s = 0.0;
                        for r in 0..m {
                            let mut kr = 0.0;
                            for q in 0..m {
                                kr += svk[ws.obs[r] * n_y + ws.obs[q]] * kg[j * m + q];
                            }
                            s += kg[i * m + r] * kr;
                        }
                        t2[i * n_x + j] += s;
                    }
                }
                symmetrize(&mut t2, n_x);
                p_cur.copy_from_slice(&t2);
            }
            af[slot * n_x..(slot + 1) * n_x].copy_from_slice(&a_cur);
            pf[slot * x2..(slot + 1) * x2].copy_from_slice(&p_cur);
            if k + 1 < n_t {
                let ak = a.at(k);
                small::matmul(ak, &a_cur, n_x, n_x, 1, &mut t1[..n_x]);
                a_cur.copy_from_slice(&t1[..n_x]);
                small::matmul(ak, &p_cur, n_x, n_x, n_x, &mut t1);
                small::matmul_nt(&t1, ak, n_x, n_x, n_x, &mut t2);
                let swk = sw.at(k);
                for i in 0..x2 {
                    t2[i] += swk[i];
                }
                symmetrize(&mut t2, n_x);
                p_cur.copy_from_slice(&t2);
            }
        }
        if !store {
            return Some((logdet, resid));
        }
        // RTS smoother, backwards; gradient contribution of each step once its smoothed
        // moments are known.
        let mut ms = af[(n_t - 1) * n_x..].to_vec();
        let mut ps = pf[(n_t - 1) * x2..].to_vec();
        let mut gain = vec![0.0; x2];
        let mut lpp = vec![0.0; x2];
        let mut dm = vec![0.0; n_x];
        let mut mfull = vec![0.0; n_x];
        let mut rvec = vec![0.0; n_y];
        let mut mm = vec![0.0; n_y * n_x];
        let mut rl = vec![0.0; n_y * n_y];
        let mut smooth = smooth;
        let mut colbuf = vec![0.0; n_x];
        for k in (0..n_t).rev() {
            if k + 1 < n_t {
                // G = P_f,k A_kᵀ P_p,k+1⁻¹  ⇒  Gᵀ = P_p⁻¹ (A_k P_f,k).
                let ak = a.at(k);
                lpp.copy_from_slice(&pp[(k + 1) * x2..(k + 2) * x2]);
                if !cholesky(&mut lpp, n_x) {
                    return None;
                }
                small::matmul(ak, &pf[k * x2..(k + 1) * x2], n_x, n_x, n_x, &mut t1);
                for j in 0..n_x {
                    for i in 0..n_x {
                        colbuf[i] = t1[i * n_x + j];
                    }
                    chol_solve(&lpp, n_x, &mut colbuf);
                    // colbuf = column j of Gᵀ = row j of G.
                    gain[j * n_x..(j + 1) * n_x].copy_from_slice(&colbuf);
                }
                // m_k = a_f + G (m_{k+1} − a_p,k+1).
                for i in 0..n_x {
                    dm[i] = ms[i] - ap[(k + 1) * n_x + i];
                }
                let mut newm = af[k * n_x..(k + 1) * n_x].to_vec();
                for i in 0..n_x {
                    for j in 0..n_x {
                        newm[i] += gain[i * n_x + j] * dm[j];
                    }
                }
                ms.copy_from_slice(&newm);
                // P_k = P_f + G (P_{k+1} − P_p,k+1) Gᵀ.
                for i in 0..x2 {
                    t2[i] = ps[i] - pp[(k + 1) * x2 + i];
                }
                small::matmul(&gain, &t2, n_x, n_x, n_x, &mut t1);
                small::matmul_nt(&t1, &gain, n_x, n_x, n_x, &mut t2);
                for i in 0..x2 {
                    ps[i] = pf[k * x2 + i] + t2[i];
                }
                symmetrize(&mut ps, n_x);
            }
            let xbar = &self.xbar[k * n_x..(k + 1) * n_x];
            for j in 0..n_x {
                mfull[j] = xbar[j] + ms[j];
            }
            if let Some(sm) = smooth.as_deref_mut() {
                sm.0[k * n_x..(k + 1) * n_x].copy_from_slice(&mfull);
                sm.1[k * x2..(k + 1) * x2].copy_from_slice(&ps);
            }
            let Some(g) = grad.as_deref_mut() else { continue };
            let y = &self.y[k * n_y..(k + 1) * n_y];
            let c = &z[k * n_th..(k + 1) * n_th];
            let svk = sv.at(k);
            ws.obs.clear();
            for i in 0..n_y {
                if y[i].is_finite() {
                    ws.obs.push(i);
                }
            }
            let m = ws.obs.len();
            if m == 0 {
                continue;
            }
            // r = y_O − b_O − C_O m;  M = r mᵀ − C_O P;  ∂C_O = −2 R⁻¹ M;  ∂b_O = −2 R⁻¹ r.
            for r in 0..m {
                let i = ws.obs[r];
                let mut s = y[i] - bias.map_or(0.0, |b| b[i]);
                for j in 0..n_x {
                    s -= c[i * n_x + j] * mfull[j];
                }
                rvec[r] = s;
                for q in 0..m {
                    rl[r * m + q] = svk[i * n_y + ws.obs[q]];
                }
            }
            if !cholesky(&mut rl[..m * m], m) {
                return None;
            }
            for r in 0..m {
                let i = ws.obs[r];
                for j in 0..n_x {
                    let mut s = rvec[r] * mfull[j];
                    for l in 0..n_x {
                        s -= c[i * n_x + l] * ps[l * n_x + j];
                    }
                    mm[r * n_x + j] = s;
                }
            }
            for j in 0..n_x {
                for r in 0..m {
                    ws.col[r] = mm[r * n_x + j];
                }
                chol_solve(&rl, m, &mut ws.col[..m]);
                for r in 0..m {
                    g[k * n_th + ws.obs[r] * n_x + j] += -2.0 * ws.col[r];
                }
            }
            if bias.is_some() {
                chol_solve(&rl, m, &mut rvec[..m]);
                for r in 0..m {
                    g[n_t * n_th + ws.obs[r]] -= 2.0 * rvec[r];
                }
            }
        }
        Some((logdet, resid))
    }

    /// Smoothed states E[x_k | y, θ] (n_T × n_x) and Cov[x_k | y, θ] at z, by the evaluator's
    /// own structure: per step (independent), RTS smoother (propagated), dense conditional
    /// (dense). `None` when Σ_y(θ) is not positive definite.
    pub fn smoothed_states(&self, z: &[f64]) -> Option<(Mat<f64>, Vec<Mat<f64>>)> {
        let (n_t, n_x, n_y) = (self.n_t, self.n_x, self.n_y);
        match &self.data {
            DataModel::Dense(d) => d.conditional_states(z),
            DataModel::Propagated { .. } => {
                let mut sm = (vec![0.0; n_t * n_x], vec![0.0; n_t * n_x * n_x]);
                self.propagated(z, None, Some(&mut sm))?;
                let means = Mat::from_fn(n_t, n_x, |k, j| sm.0[k * n_x + j]);
                let covs = (0..n_t)
                    .map(|k| Mat::from_fn(n_x, n_x, |i, j| sm.1[k * n_x * n_x + i * n_x + j]))
                    .collect();
                Some((means, covs))
            }
            DataModel::Independent { sx, sv } => {
                let bias = self.bias(z);
                let mut ws = StepWs::new(n_x, n_y);
                let mut means = Mat::zeros(n_t, n_x);
                let mut covs = Vec::with_capacity(n_t);
                let mut tmp = vec![0.0; n_y * n_x];
                for k in 0..n_t {
                    let sxk = sx.at(k);
                    self.indep_step(&mut ws, k, z, bias, sxk, sv.at(k))?;
                    let m = ws.obs.len();
                    // mean = x̄ + Fᵀ α;  cov = Σ_x − Fᵀ S⁻¹ F  (F = C_O Σ_x).
                    for j in 0..n_x {
                        let mut s = self.xbar[k * n_x + j];
                        for r in 0..m {
                            s += ws.f[r * n_x + j] * ws.alpha[r];
                        }
                        means[(k, j)] = s;
                    }
                    tmp[..m * n_x].copy_from_slice(&ws.f[..m * n_x]);
                    for j in 0..n_x {
                        for r in 0..m {
                            ws.col[r] = tmp[r * n_x + j];
                        }
                        forward(&ws.s, m, &mut ws.col[..m]);
                        for r in 0..m {
                            tmp[r * n_x + j] = ws.col[r];
                        }
                    }
                    let cov = Mat::from_fn(n_x, n_x, |i, j| {
                        let mut s = sxk[i * n_x + j];
                        for r in 0..m {
                            s -= tmp[r * n_x + i] * tmp[r * n_x + j];
                        }
                        s
                    });
                    covs.push(cov);
                }
                Some((means, covs))
            }
        }
    }

    /// Whether the block-tridiagonal Hessian is available (independent data model with a
    /// random-walk prior).
    pub fn has_block_hessian(&self) -> bool {
        matches!((&self.data, &self.prior), (DataModel::Independent { .. }, PriorModel::RandomWalk { .. }))
    }

    /// The exact Hessian ∇²J(z) in block-tridiagonal form (θ blocks per step; the bias, when
    /// estimated, as the dense border). Data term: per-step analytic n_θ×n_θ blocks (from the
    /// directional derivatives of the per-step gradient); prior: constant block-tridiagonal.
    /// `None` when the structure is not available ([`Self::has_block_hessian`]) or Σ_y(θ) is
    /// not positive definite.
    pub fn block_hessian(&self, z: &[f64]) -> Option<BlockHessian> {
        let (DataModel::Independent { sx, sv }, PriorModel::RandomWalk { inv0, inv_step, .. }) = (&self.data, &self.prior)
        else {
            return None;
        };
        let (n_t, n_x, n_y) = (self.n_t, self.n_x, self.n_y);
        let n_th = n_x * n_y;
        let b2 = n_th * n_th;
        let ne = if self.problem.estimate_bias { n_y } else { 0 };
        let mut h = BlockHessian::zeros(n_t, n_th, ne);
        let bias = self.bias(z);
        let mut ws = StepWs::new(n_x, n_y);
        for k in 0..n_t {
            let sxk = sx.at(k);
            self.indep_step(&mut ws, k, z, bias, sxk, sv.at(k))?;
            let m = ws.obs.len();
            if m == 0 {
                continue;
            }
            Self::indep_w(&mut ws);
            let xbar = &self.xbar[k * n_x..(k + 1) * n_x];
            let ndir = m * n_x + if ne > 0 { m } else { 0 };
            for dir in 0..ndir {
                // Direction: dC = e_p e_qᵀ (C_O entry (p, q)) or db = e_p.
                let (p, q, is_c) = if dir < m * n_x { (dir / n_x, dir % n_x, true) } else { (dir - m * n_x, 0, false) };
                // u = de − dS α with dS = e_p F[:,q]ᵀ + F[:,q] e_pᵀ, de = −e_p x̄_q (C) or −e_p (b).
                let mut fa = 0.0;
                if is_c {
                    for s in 0..m {
                        fa += ws.f[s * n_x + q] * ws.alpha[s];
                    }
                }
                for r in 0..m {
                    let mut u = 0.0;
                    if r == p {
                        u -= if is_c { xbar[q] } else { 1.0 };
                        u -= fa;
                    }
                    if is_c {
                        u -= ws.f[r * n_x + q] * ws.alpha[p];
                    }
                    ws.u[r] = u;
                }
                // dα = S⁻¹ u.
                for r in 0..m {
                    let mut s = 0.0;
                    for t in 0..m {
                        s += ws.sinv[r * m + t] * ws.u[t];
                    }
                    ws.dalpha[r] = s;
                }
                // v = S⁻¹ F[:, q];  S⁻¹ dS S⁻¹ = sinv[:,p] vᵀ + v sinv[p,:].
                if is_c {
                    for r in 0..m {
                        let mut s = 0.0;
                        for t in 0..m {
                            s += ws.sinv[r * m + t] * ws.f[t * n_x + q];
                        }
                        ws.v[r] = s;
                    }
                }
                for r in 0..m {
                    for s in 0..m {
                        let mut d = -ws.dalpha[r] * ws.alpha[s] - ws.alpha[r] * ws.dalpha[s];
                        if is_c {
                            d -= ws.sinv[r * m + p] * ws.v[s] + ws.v[r] * ws.sinv[p * m + s];
                        }
                        ws.dw[r * m + s] = d;
                    }
                }
                // dG = 2 dW F + 2 W dC Σ_x − 2 dα x̄ᵀ.
                for r in 0..m {
                    for j in 0..n_x {
                        let mut s = 0.0;
                        for t in 0..m {
                            s += ws.dw[r * m + t] * ws.f[t * n_x + j];
                        }
                        if is_c {
                            s += ws.w[r * m + p] * sxk[q * n_x + j];
                        }
                        ws.dg[r * n_x + j] = 2.0 * s - 2.0 * ws.dalpha[r] * xbar[j];
                    }
                }
                if is_c {
                    let col = ws.obs[p] * n_x + q;
                    let blk = &mut h.diag[k * b2..(k + 1) * b2];
                    for r in 0..m {
                        for j in 0..n_x {
                            blk[(ws.obs[r] * n_x + j) * n_th + col] += ws.dg[r * n_x + j];
                        }
                    }
                } else {
                    let col = ws.obs[p];
                    let blk = &mut h.border[k * n_th * ne..(k + 1) * n_th * ne];
                    for r in 0..m {
                        for j in 0..n_x {
                            blk[(ws.obs[r] * n_x + j) * ne + col] += ws.dg[r * n_x + j];
                        }
                        h.corner[ws.obs[r] * ne + col] += -2.0 * ws.dalpha[r];
                    }
                }
            }
            symmetrize(&mut h.diag[k * b2..(k + 1) * b2], n_th);
        }
        if ne > 0 {
            symmetrize(&mut h.corner, ne);
        }
        // Prior: 2Σ_θ0⁻¹ on block 0; each difference adds 2Q⁻¹ to blocks k, k+1 and −2Q⁻¹ to T_{k+1,k}.
        for i in 0..b2 {
            h.diag[i] += 2.0 * inv0[i];
        }
        for k in 0..n_t.saturating_sub(1) {
            let q = inv_step.at(k);
            for i in 0..b2 {
                h.diag[k * b2 + i] += 2.0 * q[i];
                h.diag[(k + 1) * b2 + i] += 2.0 * q[i];
                h.sub[k * b2 + i] -= 2.0 * q[i];
            }
        }
        Some(h)
    }
}
