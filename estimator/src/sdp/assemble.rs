//! Assembly of the SDP surrogate (method note §3) as a Clarabel conic program
//!
//! ```text
//! minimise  qᵀx   s.t.  s = b − A x ∈ K,   K = PSD(D₁) × PSD(N+1) × SOC(2 + n_w)
//! ```
//!
//! Decision vector x = [θ (n_T·n_θ, time-major, C_k row-major); b (one entry per output that is
//! observed at least once, only with `estimate_bias`); S (N(N+1)/2 entries S_ac, a ≤ c, in
//! Clarabel's svec order: column c, rows a = 0..=c); γ; β].
//!
//! (In split form, see [`assemble_with`], N more entries t follow S.)
//!
//! Cones (all in Clarabel's convention: the PSD cone holds the scaled upper-triangular svec,
//! column by column, entry (a, c) at index c(c+1)/2 + a, off-diagonals multiplied by √2):
//! 1. PSD, D₁ = N + n_T·n_x:  [ 10^p (S − Σ_v)  −C(θ) ; −C(θ)ᵀ  10^{−p} Σ_x⁻¹ ] ⪰ 0;
//! 2. PSD, N + 1:            [ S  r ; rᵀ  γ ] ⪰ 0,  r = y − C(θ) x̄ − b (observed rows);
//! 3. SOC:                   ‖(β − 1, 2w)‖ ≤ β + 1,  w = L⁻¹(θ − μ_θ)  (⇔ β ≥ ‖w‖²).
//!
//! Objective: tr(M S Mᵀ) + γ + β = Σ_{a≤c} (2 − δ_ac) G_ac S_ac + γ + β with G = MᵀM (M restricted
//! to the observed measurements); the constant −N of tr(M S Mᵀ − I) is added afterwards.
//!
//! With no observed measurement (N = 0, possible for a batch) cones 1 and 2 are constant and
//! dropped, γ is kept in a nonnegative cone, and the program reduces to the prior term.
//!
//! Everything is built as sparse triplets and converted to CSC by a counting sort over columns;
//! no dense matrix of size D₁² is ever formed.

use clarabel::algebra::CscMatrix;
use clarabel::solver::SupportedConeT;
use faer::Mat;

use crate::error::EstimatorError;
use crate::problem::{MeasurementNoise, PerStep, Problem, StateCovariance};

use super::structure::{cholesky_lower, prior_whitening, state_information, SymUpper, Whitening};

/// √2, the svec scale of an off-diagonal entry.
pub(crate) const SQRT2: f64 = std::f64::consts::SQRT_2;

/// n(n+1)/2.
#[inline]
pub(crate) fn tri(n: usize) -> usize {
    n * (n + 1) / 2
}

/// Index of entry (a, c) (either order) in Clarabel's svec of a symmetric matrix.
#[inline]
pub(crate) fn svec_index(a: usize, c: usize) -> usize {
    let (a, c) = if a <= c { (a, c) } else { (c, a) };
    tri(c) + a
}

/// Scale of entry (a, c) in the svec: 1 on the diagonal, √2 off it.
#[inline]
pub(crate) fn svec_scale(a: usize, c: usize) -> f64 {
    if a == c { 1.0 } else { SQRT2 }
}

/// L_k (lower Cholesky factor) of each block Σ_x,k of the independent state model.
pub(crate) fn state_cholesky(blocks: &PerStep<Mat<f64>>) -> Result<PerStep<Mat<f64>>, EstimatorError> {
    Ok(match blocks {
        PerStep::Constant(m) => PerStep::Constant(cholesky_lower(m, "state_covariance.blocks")?),
        PerStep::Varying(v) => PerStep::Varying(
            v.iter()
                .enumerate()
                .map(|(k, m)| cholesky_lower(m, &format!("state_covariance.blocks[{k}]")))
                .collect::<Result<_, _>>()?,
        ),
    })
}

/// The second-order cone ‖(t − 1, 2 Lᵀc)‖ ≤ t + 1 (⇔ t ≥ cᵀ L Lᵀ c = c_aᵀ Σ_x,k c_a) in rows
/// `row0 .. row0 + n_x + 2`: `t_var` is t's column, `theta_var(j)` the column of c_j.
pub(crate) fn push_variance_cone(a_mat: &mut Triplets, b: &mut [f64], row0: usize, t_var: usize, l: &Mat<f64>, theta_var: impl Fn(usize) -> usize) {
    let n_x = l.nrows();
    b[row0] = 1.0;
    a_mat.push(row0, t_var, -1.0);
    b[row0 + 1] = -1.0;
    a_mat.push(row0 + 1, t_var, -1.0);
    for m in 0..n_x {
        // (Lᵀ c)_m = Σ_{j ≥ m} L[j, m] c_j
        for j in m..n_x {
            a_mat.push(row0 + 2 + m, theta_var(j), -2.0 * l[(j, m)]);
        }
    }
}

/// The prior's second-order cone ‖(β − 1, 2w)‖ ≤ β + 1 (⇔ β ≥ ‖w‖², w = L⁻¹(θ − μ_θ)) in rows
/// `row0 .. row0 + 2 + n_w`.
pub(crate) fn push_prior_cone(a_mat: &mut Triplets, b: &mut [f64], row0: usize, beta: usize, whitening: &Whitening) {
    b[row0] = 1.0;
    a_mat.push(row0, beta, -1.0);
    b[row0 + 1] = -1.0;
    a_mat.push(row0 + 1, beta, -1.0);
    for (r, (row, &off)) in whitening.rows.iter().zip(&whitening.offset).enumerate() {
        b[row0 + 2 + r] = 2.0 * off;
        for &(j, coef) in row {
            a_mat.push(row0 + 2 + r, j, -2.0 * coef);
        }
    }
}

/// The symmetric matrix whose svec is `v` (n × n).
#[cfg(test)]
pub(crate) fn svec_to_mat(v: &[f64], n: usize) -> Mat<f64> {
    let mut m = Mat::zeros(n, n);
    for c in 0..n {
        for a in 0..=c {
            let x = v[svec_index(a, c)] / svec_scale(a, c);
            m[(a, c)] = x;
            m[(c, a)] = x;
        }
    }
    m
}

/// The symmetric matrix whose upper triangle (a ≤ c) is packed at `v[svec_index(a, c)]`
/// without scaling (how S is laid out in the decision vector).
pub(crate) fn packed_to_sym(v: &[f64], n: usize) -> Mat<f64> {
    let mut m = Mat::zeros(n, n);
    for c in 0..n {
        for a in 0..=c {
            let x = v[svec_index(a, c)];
            m[(a, c)] = x;
            m[(c, a)] = x;
        }
    }
    m
}

/// Sparse triplets, converted to CSC by a counting sort over columns (duplicates summed).
#[derive(Default)]
pub(crate) struct Triplets {
    rows: Vec<usize>,
    cols: Vec<usize>,
    vals: Vec<f64>,
}

impl Triplets {
    #[inline]
    pub fn push(&mut self, row: usize, col: usize, val: f64) {
        if val != 0.0 {
            self.rows.push(row);
            self.cols.push(col);
            self.vals.push(val);
        }
    }

    /// Push an entry even when it is zero: a structural entry whose value is data (x̄, y), so
    /// programs built from different data keep one sparsity pattern (a reused solver needs it).
    pub fn push_structural(&mut self, row: usize, col: usize, val: f64) {
        self.rows.push(row);
        self.cols.push(col);
        self.vals.push(val);
    }

    pub fn into_csc(self, m: usize, n: usize) -> CscMatrix<f64> {
        let mut colptr = vec![0usize; n + 1];
        for &c in &self.cols {
            colptr[c + 1] += 1;
        }
        for j in 0..n {
            colptr[j + 1] += colptr[j];
        }
        let nnz = self.vals.len();
        let mut next = colptr.clone();
        let mut rowval = vec![0usize; nnz];
        let mut nzval = vec![0.0; nnz];
        for t in 0..nnz {
            let c = self.cols[t];
            let p = next[c];
            rowval[p] = self.rows[t];
            nzval[p] = self.vals[t];
            next[c] += 1;
        }
        // sort rows within each column and sum duplicates
        let mut out_ptr = vec![0usize; n + 1];
        let mut w = 0usize;
        let mut buf: Vec<(usize, f64)> = Vec::new();
        for j in 0..n {
            let (s, e) = (colptr[j], colptr[j + 1]);
            buf.clear();
            buf.extend((s..e).map(|p| (rowval[p], nzval[p])));
            if !buf.windows(2).all(|x| x[0].0 < x[1].0) {
                buf.sort_by_key(|x| x.0);
            }
            let mut last: Option<usize> = None;
            for &(r, v) in &buf {
                if last == Some(r) {
                    nzval[w - 1] += v;
                } else {
                    rowval[w] = r;
                    nzval[w] = v;
                    w += 1;
                    last = Some(r);
                }
            }
            out_ptr[j + 1] = w;
        }
        rowval.truncate(w);
        nzval.truncate(w);
        CscMatrix::new(m, n, out_ptr, rowval, nzval)
    }
}

/// Where each quantity lives in the decision vector and in the constraint rows.
#[derive(Clone, Debug)]
#[allow(dead_code)] // dimensions kept for diagnostics and tests
pub(crate) struct Layout {
    pub n_t: usize,
    pub n_x: usize,
    pub n_y: usize,
    /// (k, i) of each observed scalar measurement, time-major; row a of S is `observed[a]`.
    pub observed: Vec<(usize, usize)>,
    /// Decision-vector index of b_i, per output (None: not estimated, or output never observed).
    pub bias_var: Vec<Option<usize>>,
    /// Index of S_00; S_ac (a ≤ c) is at `s_offset + svec_index(a, c)`.
    pub s_offset: usize,
    /// Whether the first LMI is in split form (t_a at `s_offset + N(N+1)/2 + a`).
    pub split: bool,
    pub gamma: usize,
    pub beta: usize,
    pub n_vars: usize,
    /// Dimension of the first LMI (0 when N = 0 and it is dropped).
    pub lmi1_dim: usize,
    /// Dimension of the second LMI (0 when dropped).
    pub lmi2_dim: usize,
    /// Number of constraint rows.
    pub n_rows: usize,
}

impl Layout {
    /// N, the number of observed scalar measurements.
    pub fn n_obs(&self) -> usize {
        self.observed.len()
    }
    /// Number of θ entries.
    pub fn n_theta_total(&self) -> usize {
        self.n_t * self.n_x * self.n_y
    }
}

/// The conic program, ready for Clarabel.
pub(crate) struct Conic {
    pub P: CscMatrix<f64>,
    pub q: Vec<f64>,
    pub A: CscMatrix<f64>,
    pub b: Vec<f64>,
    pub cones: Vec<SupportedConeT<f64>>,
    pub layout: Layout,
    /// The prior whitening used in the SOC (kept for diagnostics and tests).
    #[allow(dead_code)]
    pub whitening: Whitening,
    /// Σ_x⁻¹ as used in the first LMI (kept for diagnostics and tests).
    #[allow(dead_code)]
    pub information: SymUpper,
}

/// The observed measurements (k, i), time-major.
pub(crate) fn observed_list(problem: &Problem) -> Vec<(usize, usize)> {
    let mut v = Vec::with_capacity(problem.n_t() * problem.n_y());
    for k in 0..problem.n_t() {
        for i in 0..problem.n_y() {
            if problem.observed(k, i) {
                v.push((k, i));
            }
        }
    }
    v
}

/// Σ_v restricted to the observed measurements, upper triangle (a ≤ c) as (a, c, value).
fn observed_noise(problem: &Problem, observed: &[(usize, usize)]) -> Vec<(usize, usize, f64)> {
    let n_y = problem.n_y();
    let mut out = Vec::new();
    match &problem.measurement_noise {
        MeasurementNoise::Blocks(blocks) => {
            // observed rows of one step are consecutive in `observed`
            let mut a0 = 0;
            while a0 < observed.len() {
                let k = observed[a0].0;
                let mut a1 = a0;
                while a1 < observed.len() && observed[a1].0 == k {
                    a1 += 1;
                }
                let blk = blocks.at(k);
                for c in a0..a1 {
                    for a in a0..=c {
                        out.push((a, c, blk[(observed[a].1, observed[c].1)]));
                    }
                }
                a0 = a1;
            }
        }
        MeasurementNoise::Dense(m) => {
            for c in 0..observed.len() {
                let (kc, ic) = observed[c];
                for a in 0..=c {
                    let (ka, ia) = observed[a];
                    out.push((a, c, m[(ka * n_y + ia, kc * n_y + ic)]));
                }
            }
        }
    }
    out
}

/// Whether the first LMI can be split exactly into an N × N PSD cone and one small
/// second-order cone per measurement: independent model and at most one observed output per
/// step (the separate-rows case). See [`assemble_with`].
pub(crate) fn splits(problem: &Problem, observed: &[(usize, usize)]) -> bool {
    matches!(problem.state_covariance, StateCovariance::Independent { .. })
        && observed.windows(2).all(|w| w[0].0 != w[1].0)
}

/// Build the conic program; `allow_split = false` always writes the first LMI whole.
///
/// **Split form** of the first LMI (independent model, one observed output per step): its
/// sparsity graph is chordal with cliques {S} and {measurement a, states of its step}, so by the
/// chordal decomposition theorem (what Clarabel's decomposition would do) and a Schur complement
/// on each 1 × 1 clique block,
///
/// ```text
/// [ 10^p (S − Σ_v)  −C ; −Cᵀ  10^{−p} Σ_x⁻¹ ] ⪰ 0
///   ⇔  ∃ t:  10^p (S − Σ_v − diag(t)) ⪰ 0  and  t_a ≥ c_aᵀ Σ_x,k c_a = ‖L_kᵀ c_a‖²  (each a)
/// ```
///
/// with c_a = C_k[i, :]ᵀ for measurement a = (k, i) and L_k Lᵀ_k = Σ_x,k. Each t_a bound is the
/// second-order cone ‖(t_a − 1, 2 L_kᵀ c_a)‖ ≤ t_a + 1. Same optimum (θ, b, S, γ, β); Clarabel
/// then handles n_x + 2-sized second-order cones instead of n_T tiny PSD cones.
pub(crate) fn assemble_with(problem: &Problem, allow_split: bool) -> Result<Conic, EstimatorError> {
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let n_theta = n_x * n_y;
    let observed = observed_list(problem);
    let N = observed.len();
    let p = problem.sdp_scaling.exponent();
    let (f1, f2) = (10f64.powf(p), 10f64.powf(-p));

    // ---- decision-vector layout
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
    let s_offset = next;
    next += tri(N);
    let split = allow_split && N > 0 && splits(problem, &observed);
    let t_offset = next;
    if split {
        next += N;
    }
    let gamma = next;
    let beta = next + 1;
    let n_vars = next + 2;

    let information = state_information(problem)?;
    let whitening = prior_whitening(problem)?;
    let n_w = whitening.rows.len();

    let (lmi1_dim, lmi2_dim) = if N == 0 {
        (0, 0)
    } else if split {
        (N, N + 1)
    } else {
        (N + n_t * n_x, N + 1)
    };
    let base2 = tri(lmi1_dim);
    let base_t = base2 + if N > 0 { tri(lmi2_dim) } else { 1 };
    let base3 = base_t + if split { N * (n_x + 2) } else { 0 };
    let n_rows = base3 + 2 + n_w;

    let mut A = Triplets::default();
    let mut b = vec![0.0; n_rows];
    let theta_var = |k: usize, i: usize, j: usize| k * n_theta + i * n_x + j;

    if N > 0 {
        // ---- cone 1: [ f1 (S − Σ_v)  −C ; −Cᵀ  f2 Σ_x⁻¹ ] ⪰ 0
        for c in 0..N {
            for a in 0..=c {
                let w = svec_scale(a, c);
                A.push(svec_index(a, c), s_offset + svec_index(a, c), -f1 * w);
            }
        }
        for (a, c, v) in observed_noise(problem, &observed) {
            b[svec_index(a, c)] -= f1 * svec_scale(a, c) * v;
        }
        if split {
            // 10^p (S − Σ_v − diag(t)) ⪰ 0 and ‖(t_a − 1, 2 L_kᵀ c_a)‖ ≤ t_a + 1
            let StateCovariance::Independent { blocks } = &problem.state_covariance else { unreachable!() };
            let chol = state_cholesky(blocks)?;
            let width = n_x + 2;
            for (a, &(k, i)) in observed.iter().enumerate() {
                A.push(svec_index(a, a), t_offset + a, f1);
                push_variance_cone(&mut A, &mut b, base_t + a * width, t_offset + a, chol.at(k), |j| theta_var(k, i, j));
            }
        } else {
            for (a, &(k, i)) in observed.iter().enumerate() {
                for j in 0..n_x {
                    // entry (a, N + k n_x + j) of the matrix is −θ_{k,i,j}: s = −√2 θ ⇒ A = +√2
                    A.push(svec_index(a, N + k * n_x + j), theta_var(k, i, j), SQRT2);
                }
            }
            for &(u, v, val) in &information.entries {
                b[svec_index(N + u, N + v)] += f2 * svec_scale(u, v) * val;
            }
        }

        // ---- cone 2: [ S  r ; rᵀ  γ ] ⪰ 0
        for c in 0..N {
            for a in 0..=c {
                A.push(base2 + svec_index(a, c), s_offset + svec_index(a, c), -svec_scale(a, c));
            }
        }
        for (a, &(k, i)) in observed.iter().enumerate() {
            // s = √2 r_a = √2 (y − Σ_j θ_{k,i,j} x̄_{k,j} − b_i)
            let row = base2 + svec_index(a, N);
            b[row] = SQRT2 * problem.measurements[(k, i)];
            for j in 0..n_x {
                A.push(row, theta_var(k, i, j), SQRT2 * problem.nominal_state[(k, j)]);
            }
            if let Some(bv) = bias_var[i] {
                A.push(row, bv, SQRT2);
            }
        }
        A.push(base2 + svec_index(N, N), gamma, -1.0);
    } else {
        // γ ≥ 0 only
        A.push(base2, gamma, -1.0);
    }

    // ---- cone 3: ‖(β − 1, 2w)‖ ≤ β + 1
    push_prior_cone(&mut A, &mut b, base3, beta, &whitening);

    // ---- objective
    let mut q = vec![0.0; n_vars];
    q[gamma] = 1.0;
    q[beta] = 1.0;
    match &problem.sdp_scaling.matrix_scale {
        None => {
            for a in 0..N {
                q[s_offset + svec_index(a, a)] = 1.0;
            }
        }
        Some(m) => {
            let idx: Vec<usize> = observed.iter().map(|&(k, i)| k * n_y + i).collect();
            let mo = Mat::from_fn(N, N, |r, c| m[(idx[r], idx[c])]);
            let g = mo.transpose() * &mo;
            for c in 0..N {
                for a in 0..=c {
                    q[s_offset + svec_index(a, c)] = if a == c { g[(a, a)] } else { g[(a, c)] + g[(c, a)] };
                }
            }
        }
    }

    let mut cones = Vec::with_capacity(3);
    if N > 0 {
        cones.push(SupportedConeT::PSDTriangleConeT(lmi1_dim));
        cones.push(SupportedConeT::PSDTriangleConeT(lmi2_dim));
        if split {
            cones.extend((0..N).map(|_| SupportedConeT::SecondOrderConeT(n_x + 2)));
        }
    } else {
        cones.push(SupportedConeT::NonnegativeConeT(1));
    }
    cones.push(SupportedConeT::SecondOrderConeT(2 + n_w));

    let layout = Layout {
        n_t,
        n_x,
        n_y,
        observed,
        bias_var,
        s_offset,
        split,
        gamma,
        beta,
        n_vars,
        lmi1_dim,
        lmi2_dim,
        n_rows,
    };
    Ok(Conic {
        P: CscMatrix::zeros((n_vars, n_vars)),
        q,
        A: A.into_csc(n_rows, n_vars),
        b,
        cones,
        layout,
        whitening,
        information,
    })
}
