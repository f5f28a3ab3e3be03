//! Noise scales and the output-map prior of one output row chosen by the evidence (type-II
//! maximum likelihood), exactly, by the Kalman filter's prediction-error decomposition.
//!
//! For one output row the model is the dual Kalman smoother's ([`crate::smoother`]): with
//! d_k = θ_k − μ_k the deviation of the output map from the prior mean,
//!
//! ```text
//! d_0 ~ N(0, Σ_θ0),   d_{k+1} = d_k + η_k,   η_k ~ N(0, Σ_η,k),
//! y_k − x̄_kᵀ μ_k = x̄_kᵀ d_k + ε_k,   ε_k ~ N(0, r_k),   r_k = σ_v,k² + μ_kᵀ P_k μ_k,
//! ```
//!
//! (P_k the marginal covariance of the state deviation, [`crate::smoother::marginal_state_covariances`]).
//! The model is linear-Gaussian, so the evidence is exact:
//!
//! ```text
//! −2 log p(y) = Σ_{k observed} [ log 2π S_k + e_k² / S_k ]
//! ```
//!
//! with e_k and S_k the Kalman filter's one-step prediction error and its variance
//! ([`neg2_log_evidence`], O(n_T·n_x²) per evaluation).
//!
//! **What is chosen** ([`choose_row`]): the three scales of the row's problem,
//!
//! ```text
//! σ_v² = s²,   Σ_η = λ_η · (s² / s_0²) · Σ_η⁰,   Σ_θ0 = λ_0 · (s² / s_0²) · Σ_θ0⁰,
//! ```
//!
//! relative to the row's problem as given (s_0 its σ_v, Σ_η⁰ and Σ_θ0⁰ its prior). Written this
//! way every variance of the model is proportional to s², so for fixed (λ_η, λ_0) the best s² is
//! closed-form: ŝ² = (1/N) Σ_k e_k²/S̃_k with the filter run at s = 1 (the profile likelihood),
//! clamped to [floor², (10·std y)²], or the caller's σ_v when given. The search is then over
//! (log10 λ_η, log10 λ_0) in [`STEP_BOUNDS`] × [`INITIAL_BOUNDS`]: an integer grid on each
//! coordinate followed by golden-section refinement (tolerance 0.02 in log10), two rounds, about
//! 70 filter passes in all.
//!
//! **Cross-validation instead of the likelihood** ([`Criterion::CrossValidation`]). The ratio of
//! the prior's scales to σ_v² decides the map (the posterior mean depends on nothing else); the
//! likelihood chooses it well when the model is right, but the seabed's relief is not a random
//! walk: at the beam rate its steps are positively correlated, and the likelihood of the
//! order-1 model reads that correlation as less white noise (σ_v far below the truth at σ =
//! 0.1 on rough seabeds, the map then copies the noise). Generalised cross-validation (Craven &
//! Wahba 1979) instead estimates the map's mean squared error at the samples whatever the
//! prior, from the same filter plus one backward pass (the disturbance smoother of Durbin &
//! Koopman 2012, §4.5): with u_k = e_k/S_k − g_kᵀ r_k and D_k = 1/S_k + g_kᵀ N_k g_k (r_k, N_k
//! the backward recursion r_{k−1} = h_k e_k/S_k + L_kᵀ r_k, N_{k−1} = h_k h_kᵀ/S_k + L_kᵀ N_k L_k,
//! L_k = I − g_k h_kᵀ), the residual is y_k − ŷ_k = R_k u_k and the hat matrix' diagonal
//! 1 − H_kk = R_k D_k, so
//!
//! ```text
//! GCV(λ_η, λ_0) = N · Σ_k (R_k u_k)² / (Σ_k R_k D_k)²
//! ```
//!
//! ([`gcv_score`]; N observed samples, the sums over them; it depends on the ratios only).
//! The search is the same, over the same bounds, minimising GCV; σ_v is then profiled by the
//! likelihood at the chosen ratio (the closed form above). GCV has its own failure: a spurious
//! minimum near interpolation (Σ_η large, 1 − H_kk → 0, numerator and denominator both → 0),
//! which on the simulated grid (issue 16, session 8) sent 5 of 40 cases at σ ≥ 0.5 to the raw
//! samples. Both criteria therefore fail the same way — by following the noise — so the choice
//! kept is the **smoother of the two** (the smaller Σ_η ratio λ_η; `chosen_by` says whose).
//! Cost: one likelihood search and one GCV search (each GCV pass about twice a filter pass).
//!
//! **Σ_x.** In this model the state deviation only adds μ_kᵀ P_k μ_k to the white output noise:
//! the evidence cannot tell it from σ_v (the Laplace evidence of the full MAP cost, which can,
//! drove the Σ_x factor to its lower bound on every recorded run probed in issue #16). The
//! chosen problem therefore attributes the white part to σ_v and scales Σ_x (factor
//! `state_factor` ≤ 1) so that its output contribution max_k μ_kᵀ P_k μ_k is at most
//! [`STATE_SHARE`] of σ_v²; the reported log evidence is the exact one of that final problem.
//! With Σ_x that small the MAP cost J is the linear-Gaussian model's up to that share, so the
//! MAP estimate for these scales is (to that share) the posterior mean of the model whose
//! evidence was maximised.

use crate::error::EstimatorError;
use crate::problem::{MeasurementNoise, PerStep, Prior, Problem, StateCovariance};
use faer::Mat;
use serde::{Deserialize, Serialize};

/// Bounds of log10 λ_η (the step-variance factor relative to the σ_v-scaled prior).
pub const STEP_BOUNDS: (f64, f64) = (-10.0, 8.0);
/// Bounds of log10 λ_0 (the initial-spread factor).
pub const INITIAL_BOUNDS: (f64, f64) = (-6.0, 6.0);
/// Largest share of σ_v² left to the state deviation's output contribution μ_kᵀ P_k μ_k.
pub const STATE_SHARE: f64 = 1e-4;

/// What chooses the ratio of the prior's scales to σ_v² (module documentation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Criterion {
    /// Type-II maximum likelihood: the exact evidence.
    #[default]
    Evidence,
    /// Generalised cross-validation of the smoothed map; σ_v then by the likelihood.
    CrossValidation,
}

/// Options of [`choose_row`].
#[derive(Clone, Debug, PartialEq)]
pub struct EvidenceOptions {
    /// Lower bound of σ_v (the row's units).
    pub sigma_v_floor: f64,
    /// A σ_v given by the caller: used as given, only the prior's scales are chosen.
    pub sigma_v: Option<f64>,
    /// What chooses the prior's scales.
    pub criterion: Criterion,
}

/// The scales chosen for one row and how.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RowEvidence {
    /// The chosen measurement-noise std σ_v.
    pub sigma_v: f64,
    /// Factor on the given problem's Σ_η.
    pub step_factor: f64,
    /// Factor on the given problem's Σ_θ0.
    pub initial_factor: f64,
    /// Factor on the given problem's Σ_x.
    pub state_factor: f64,
    /// The exact log evidence log p(y) of the chosen problem's linear-Gaussian model.
    pub log_evidence: f64,
    /// The criterion asked for.
    #[serde(default)]
    pub criterion: Criterion,
    /// Whose choice was kept: with cross-validation, the smoother of the GCV and the likelihood
    /// choices (module documentation).
    #[serde(default)]
    pub chosen_by: Criterion,
    /// The GCV score (module documentation) at the chosen scales, in the row's units squared:
    /// the estimate of the smoothed map's mean squared error plus σ_v² (cross-validation only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gcv: Option<f64>,
    /// Kalman filter passes used.
    pub evaluations: usize,
    /// σ_v at its floor (the data are reproduced to within the floor).
    pub sigma_v_at_floor: bool,
    /// σ_v as the caller gave it.
    pub sigma_v_given: bool,
    /// Which search bounds the optimum sits on ("step", "initial"; empty when interior).
    pub at_bounds: Vec<String>,
    /// How it was found.
    pub method: String,
}

/// The pieces of a single-row problem the filter needs, as plain row-major arrays (the search
/// runs about 70 filter passes over them).
struct RowModel {
    n_x: usize,
    /// x̄_k, n_T × n_x, row-major.
    h: Vec<f64>,
    /// y_k − x̄_kᵀ μ_k (NaN = missing).
    innov: Vec<f64>,
    /// μ_kᵀ P_k μ_k.
    q: Vec<f64>,
    /// σ_v,k².
    r: Vec<f64>,
    /// Σ_θ0, n_x × n_x row-major.
    initial: Vec<f64>,
    /// Σ_η,k, n_x × n_x row-major.
    step: PerStep<Vec<f64>>,
}

impl RowModel {
    fn n_t(&self) -> usize {
        self.innov.len()
    }

    /// x̄_k.
    fn h_row(&self, k: usize) -> &[f64] {
        &self.h[k * self.n_x..(k + 1) * self.n_x]
    }
}

/// A matrix as one row-major vector.
fn row_major(m: &Mat<f64>) -> Vec<f64> {
    (0..m.nrows()).flat_map(|i| (0..m.ncols()).map(move |j| m[(i, j)])).collect()
}

fn row_model(problem: &Problem) -> Result<RowModel, EstimatorError> {
    if problem.n_y() != 1 {
        return Err(unsupported(format!("the evidence is per output row; the problem has {} rows (use Problem::row)", problem.n_y())));
    }
    if problem.estimate_bias {
        return Err(unsupported("the exact evidence is implemented without an output bias (estimate_bias)".into()));
    }
    let (n_t, n_x) = (problem.n_t(), problem.n_x());
    let Prior::RandomWalk { mean, initial_cov, step_cov } = &problem.prior else {
        return Err(unsupported("the exact evidence needs the random-walk prior".into()));
    };
    let r: Vec<f64> = match &problem.measurement_noise {
        MeasurementNoise::Blocks(b) => (0..n_t).map(|k| b.at(k)[(0, 0)]).collect(),
        MeasurementNoise::Dense(_) => return Err(unsupported("the exact evidence needs block-diagonal measurement noise".into())),
    };
    if matches!(problem.state_covariance, StateCovariance::Dense(_)) {
        return Err(unsupported("the exact evidence needs the independent or propagated state covariance".into()));
    }
    let p = crate::smoother::marginal_state_covariances(problem);
    let mut q = Vec::with_capacity(n_t);
    let mut innov = Vec::with_capacity(n_t);
    for k in 0..n_t {
        let mut s = 0.0;
        let mut m = 0.0;
        for a in 0..n_x {
            m += problem.nominal_state[(k, a)] * mean[(k, a)];
            for b in 0..n_x {
                s += mean[(k, a)] * p[k][(a, b)] * mean[(k, b)];
            }
        }
        q.push(s.max(0.0));
        innov.push(problem.measurements[(k, 0)] - m);
    }
    Ok(RowModel {
        n_x,
        h: row_major(&problem.nominal_state),
        innov,
        q,
        r,
        initial: row_major(initial_cov),
        step: step_cov.map(row_major),
    })
}

fn unsupported(reason: String) -> EstimatorError {
    EstimatorError::Numerical { stage: "evidence".into(), reason }
}

/// The filter's sums for variances scaled as Σ_θ0·a_0, Σ_η·a_η, r_k·a_r + q_k·a_q:
/// (N, Σ log S_k, Σ e_k²/S_k). `None` when a variance is not positive.
fn filter(m: &RowModel, a0: f64, a_eta: f64, a_r: f64, a_q: f64) -> Option<(usize, f64, f64)> {
    filter_pass(m, a0, a_eta, a_r, a_q, None)
}

/// What the backward pass of [`gcv_of`] needs from each observed step of the filter.
#[derive(Default)]
struct FilterRecord {
    /// Observed step indices, in time order.
    steps: Vec<usize>,
    /// e_k, S_k and R_k per observed step.
    e: Vec<f64>,
    s: Vec<f64>,
    r: Vec<f64>,
    /// The gains g_k = P_k h_k / S_k, n_x per observed step.
    g: Vec<f64>,
}

/// [`filter`], recording e_k, S_k, R_k and g_k into `record` when given.
fn filter_pass(m: &RowModel, a0: f64, a_eta: f64, a_r: f64, a_q: f64, mut record: Option<&mut FilterRecord>) -> Option<(usize, f64, f64)> {
    let n_x = m.n_x;
    let mut d = vec![0.0; n_x];
    let mut p: Vec<f64> = m.initial.iter().map(|v| a0 * v).collect();
    let (mut n, mut logdet, mut quad) = (0usize, 0.0, 0.0);
    let mut ph = vec![0.0; n_x];
    let mut g = vec![0.0; n_x];
    let mut mh = vec![0.0; n_x];
    for k in 0..m.n_t() {
        if k > 0 {
            for (p_i, s_i) in p.iter_mut().zip(m.step.at(k - 1)) {
                *p_i += a_eta * s_i;
            }
        }
        let e0 = m.innov[k];
        if !e0.is_finite() {
            continue;
        }
        let h = m.h_row(k);
        // S = hᵀ P h + r; k = P h / S.
        let mut s_k = a_r * m.r[k] + a_q * m.q[k];
        let r_k = s_k;
        let mut e = e0;
        for (i, p_row) in p.chunks_exact(n_x.max(1)).enumerate() {
            let v = dot(p_row, h);
            ph[i] = v;
            s_k += h[i] * v;
            e -= h[i] * d[i];
        }
        if !(s_k > 0.0 && s_k.is_finite()) {
            return None;
        }
        n += 1;
        logdet += s_k.ln();
        quad += e * e / s_k;
        for i in 0..n_x {
            g[i] = ph[i] / s_k;
            d[i] += g[i] * e;
        }
        if let Some(rec) = record.as_deref_mut() {
            rec.steps.push(k);
            rec.e.push(e);
            rec.s.push(s_k);
            rec.r.push(r_k);
            rec.g.extend_from_slice(&g);
        }
        joseph_update(&mut p, &mut mh, h, &g, &ph, r_k);
    }
    Some((n, logdet, quad))
}

/// Σ_j a_j b_j, summed from 0 in index order.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).fold(0.0, |v, (x, y)| v + x * y)
}

/// The Joseph-form update in O(n_x²): P⁺ = (I − g hᵀ) P (I − g hᵀ)ᵀ + r g gᵀ, as
/// M = P − g (P h)ᵀ; P⁺ = M − (M h) gᵀ + r g gᵀ, then symmetrised. `mh` is scratch (n_x).
fn joseph_update(p: &mut [f64], mh: &mut [f64], h: &[f64], g: &[f64], ph: &[f64], r_k: f64) {
    let n_x = h.len();
    // P's rows (a positive chunk length: with n_x = 0, P is empty and nothing runs).
    let row_len = n_x.max(1);
    for (p_row, g_i) in p.chunks_exact_mut(row_len).zip(g) {
        for (p_ij, ph_j) in p_row.iter_mut().zip(ph) {
            *p_ij -= g_i * ph_j;
        }
    }
    for (mh_i, p_row) in mh.iter_mut().zip(p.chunks_exact(row_len)) {
        *mh_i = dot(p_row, h);
    }
    for ((p_row, mh_i), g_i) in p.chunks_exact_mut(row_len).zip(mh.iter()).zip(g) {
        for (p_ij, g_j) in p_row.iter_mut().zip(g) {
            *p_ij += -mh_i * g_j + r_k * g_i * g_j;
        }
    }
    for i in 0..n_x {
        for j in 0..i {
            let v = 0.5 * (p[i * n_x + j] + p[j * n_x + i]);
            p[i * n_x + j] = v;
            p[j * n_x + i] = v;
        }
    }
}

/// The GCV score of a filter pass (module documentation) by the disturbance smoother's
/// backward recursion: N · Σ (R_k u_k)² / (Σ R_k D_k)². `None` when the trace vanishes.
fn gcv_of(m: &RowModel, rec: &FilterRecord) -> Option<f64> {
    let n_x = m.n_x;
    let mut r = vec![0.0; n_x];
    let mut big_n = vec![0.0; n_x * n_x];
    let mut ng = vec![0.0; n_x];
    let (mut rss, mut trace) = (0.0, 0.0);
    // Between observed steps the transition is the identity: r and N carry over unchanged.
    for (j, &k) in rec.steps.iter().enumerate().rev() {
        let (e, s_k, r_k) = (rec.e[j], rec.s[j], rec.r[j]);
        let g = &rec.g[j * n_x..(j + 1) * n_x];
        let (mut gr, mut gng) = (0.0, 0.0);
        for a in 0..n_x {
            let mut v = 0.0;
            for b in 0..n_x {
                v += big_n[a * n_x + b] * g[b];
            }
            ng[a] = v;
            gr += g[a] * r[a];
        }
        for a in 0..n_x {
            gng += g[a] * ng[a];
        }
        let u = e / s_k - gr;
        let dk = 1.0 / s_k + gng;
        rss += (r_k * u).powi(2);
        trace += r_k * dk;
        // r ← h e/S + Lᵀ r;  N ← h hᵀ/S + Lᵀ N L, with L = I − g hᵀ.
        let h = m.h_row(k);
        for a in 0..n_x {
            let h_a = h[a];
            r[a] += h_a * (e / s_k - gr);
        }
        for a in 0..n_x {
            let h_a = h[a];
            for b in 0..n_x {
                let h_b = h[b];
                big_n[a * n_x + b] += -h_a * ng[b] - ng[a] * h_b + h_a * h_b * (gng + 1.0 / s_k);
            }
        }
    }
    let n = rec.steps.len() as f64;
    (trace > 0.0 && trace.is_finite() && rss.is_finite()).then(|| n * rss / (trace * trace))
}

/// The GCV score (module documentation) of the row problem as given: the estimate of the
/// smoothed map's mean squared error at the samples plus σ_v², in the row's units squared.
pub fn gcv_score(problem: &Problem) -> Result<f64, EstimatorError> {
    let m = row_model(problem)?;
    let mut rec = FilterRecord::default();
    Ok(match filter_pass(&m, 1.0, 1.0, 1.0, 1.0, Some(&mut rec)) {
        Some(_) => gcv_of(&m, &rec).unwrap_or(f64::INFINITY),
        None => f64::INFINITY,
    })
}

/// −2 log p(y) of the row's linear-Gaussian model (module documentation) for the problem as
/// given: exact, by the prediction-error decomposition. +∞ when a variance is not positive.
pub fn neg2_log_evidence(problem: &Problem) -> Result<f64, EstimatorError> {
    let m = row_model(problem)?;
    Ok(match filter(&m, 1.0, 1.0, 1.0, 1.0) {
        Some((n, logdet, quad)) => n as f64 * (2.0 * std::f64::consts::PI).ln() + logdet + quad,
        None => f64::INFINITY,
    })
}

/// The row problem with its scales replaced: σ_v² = `sigma_v`², Σ_η·`step_factor`,
/// Σ_θ0·`initial_factor`, Σ_x·`state_factor` (propagated model: Σ_x0 and Σ_w scaled).
pub fn rescaled_row(problem: &Problem, sigma_v: f64, step_factor: f64, initial_factor: f64, state_factor: f64) -> Problem {
    let mut p = crate::noise_scale::rescaled(problem, state_factor, 1.0);
    p.measurement_noise = MeasurementNoise::Blocks(PerStep::Constant(Mat::from_fn(1, 1, |_, _| sigma_v * sigma_v)));
    if let Prior::RandomWalk { mean, initial_cov, step_cov } = &problem.prior {
        p.prior = Prior::RandomWalk {
            mean: mean.clone(),
            initial_cov: faer::Scale(initial_factor) * initial_cov,
            step_cov: step_cov.map(|m| faer::Scale(step_factor) * m),
        };
    }
    p
}

struct Search<'a> {
    m: &'a RowModel,
    /// s_0² (the given problem's σ_v² at step 0).
    s0_sq: f64,
    bounds_s_sq: (f64, f64),
    fixed_s_sq: Option<f64>,
    criterion: Criterion,
    best: (f64, f64, f64, f64),
    seen: Vec<(f64, f64, f64, f64)>,
    evaluations: usize,
}

impl Search<'_> {
    /// The criterion at (log10 λ_η, log10 λ_0), smaller is better: −2 log p(y) profiled over s²,
    /// or the GCV score (s² then profiled by the likelihood all the same).
    fn eval(&mut self, le: f64, l0: f64) -> f64 {
        if let Some(&(_, _, v, _)) = self.seen.iter().find(|&&(a, b, _, _)| a == le && b == l0) {
            return v;
        }
        let (lam_e, lam_0) = (10f64.powf(le), 10f64.powf(l0));
        // At s = 1: Σ_η = λ_η Σ_η⁰ / s_0², Σ_θ0 = λ_0 Σ_θ0⁰ / s_0², r = σ_v,k²/s_0² (the row's
        // relative noise profile), q ignored (see the module documentation).
        self.evaluations += 1;
        let mut rec = (self.criterion == Criterion::CrossValidation).then(FilterRecord::default);
        let v = match filter_pass(self.m, lam_0 / self.s0_sq, lam_e / self.s0_sq, 1.0 / self.s0_sq, 0.0, rec.as_mut()) {
            Some((n, logdet, quad)) if n > 0 => {
                let s_sq = match self.fixed_s_sq {
                    Some(s) => s,
                    None => (quad / n as f64).clamp(self.bounds_s_sq.0, self.bounds_s_sq.1),
                };
                let v = match &rec {
                    Some(rec) => gcv_of(self.m, rec).map_or(f64::INFINITY, |g| g),
                    None => n as f64 * (2.0 * std::f64::consts::PI * s_sq).ln() + logdet + quad / s_sq,
                };
                self.seen.push((le, l0, v, s_sq));
                if v < self.best.2 {
                    self.best = (le, l0, v, s_sq);
                }
                v
            }
            _ => f64::INFINITY,
        };
        if v.is_finite() { v } else { f64::INFINITY }
    }

    /// The coordinate search of the module documentation: an integer grid on each coordinate,
    /// then golden-section refinement, two rounds.
    fn run(&mut self) {
        let bounds = [STEP_BOUNDS, INITIAL_BOUNDS];
        self.eval(0.0, 0.0);
        for round in 0..2 {
            for (coord, &(lo, hi)) in bounds.iter().enumerate() {
                let width = if round == 0 {
                    let mut t = lo;
                    while t <= hi + 1e-9 {
                        self.at(coord, t);
                        t += 1.0;
                    }
                    1.0
                } else {
                    0.5
                };
                let centre = if coord == 0 { self.best.0 } else { self.best.1 };
                self.golden(coord, (centre - width).max(lo), (centre + width).min(hi), 0.02);
            }
        }
    }

    fn at(&mut self, coord: usize, t: f64) -> f64 {
        if coord == 0 { self.eval(t, self.best.1) } else { self.eval(self.best.0, t) }
    }

    fn golden(&mut self, coord: usize, lo: f64, hi: f64, tol: f64) {
        let r = (5f64.sqrt() - 1.0) / 2.0;
        let (mut a, mut b) = (lo, hi);
        let mut c = b - r * (b - a);
        let mut d = a + r * (b - a);
        let mut fc = self.at(coord, c);
        let mut fd = self.at(coord, d);
        while b - a > tol {
            if fc <= fd {
                b = d;
                d = c;
                fd = fc;
                c = b - r * (b - a);
                fc = self.at(coord, c);
            } else {
                a = c;
                c = d;
                fc = fd;
                d = a + r * (b - a);
                fd = self.at(coord, d);
            }
        }
    }
}

/// Choose σ_v, the Σ_η and Σ_θ0 factors (and the Σ_x factor) of a single-row problem by its
/// exact evidence (module documentation); returns the rescaled problem and the choice.
///
/// Needs one output row, the random-walk prior, block-diagonal Σ_v, no bias; errors say which
/// is missing.
pub fn choose_row(problem: &Problem, options: &EvidenceOptions) -> Result<(Problem, RowEvidence), EstimatorError> {
    problem.validate()?;
    if !(options.sigma_v_floor.is_finite() && options.sigma_v_floor > 0.0) {
        return Err(EstimatorError::Numerical { stage: "evidence".into(), reason: "sigma_v_floor must be positive".into() });
    }
    let m = row_model(problem)?;
    let obs: Vec<f64> = (0..problem.n_t()).map(|k| problem.measurements[(k, 0)]).filter(|v| v.is_finite()).collect();
    if obs.len() < 3 {
        return Err(EstimatorError::Numerical { stage: "evidence".into(), reason: format!("needs at least 3 observed samples, found {}", obs.len()) });
    }
    let mean = obs.iter().sum::<f64>() / obs.len() as f64;
    let spread = (obs.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / obs.len() as f64).sqrt();
    let floor_sq = options.sigma_v_floor.powi(2);
    let upper_sq = (10.0 * spread).powi(2).max(floor_sq);
    let s0_sq = m.r[0];
    let search = |criterion| {
        let mut s = Search {
            m: &m,
            s0_sq,
            bounds_s_sq: (floor_sq, upper_sq),
            fixed_s_sq: options.sigma_v.map(|v| v * v),
            criterion,
            best: (0.0, 0.0, f64::INFINITY, s0_sq),
            seen: Vec::new(),
            evaluations: 0,
        };
        s.run();
        s
    };
    let ml = search(Criterion::Evidence);
    // Cross-validation keeps the smoother of its choice and the likelihood's (the smaller
    // Σ_η ratio): both fail by following the noise — the likelihood where the relief's steps are
    // correlated, GCV at its spurious minimum near interpolation (module documentation).
    let (best, evaluations, chosen_by, gcv) = match options.criterion {
        Criterion::Evidence => (ml.best, ml.evaluations, Criterion::Evidence, None),
        Criterion::CrossValidation => {
            let mut cv = search(Criterion::CrossValidation);
            if cv.best.0 <= ml.best.0 {
                (cv.best, ml.evaluations + cv.evaluations, Criterion::CrossValidation, Some(cv.best.2))
            } else {
                let g = cv.eval(ml.best.0, ml.best.1);
                (ml.best, ml.evaluations + cv.evaluations, Criterion::Evidence, g.is_finite().then_some(g))
            }
        }
    };
    let (le, l0, v, s_sq) = best;
    if !v.is_finite() {
        return Err(EstimatorError::Numerical { stage: "evidence".into(), reason: "the evidence could not be evaluated at any scale".into() });
    }
    let sigma_v = s_sq.sqrt();
    let ratio = s_sq / s0_sq;
    let (step_factor, initial_factor) = (10f64.powf(le) * ratio, 10f64.powf(l0) * ratio);
    let q_max = m.q.iter().copied().fold(0.0, f64::max);
    let state_factor = if q_max > 0.0 { (STATE_SHARE * s_sq / q_max).min(1.0) } else { 1.0 };
    let chosen = rescaled_row(problem, sigma_v, step_factor, initial_factor, state_factor);
    let log_evidence = -0.5 * neg2_log_evidence(&chosen)?;
    let mut at_bounds = Vec::new();
    let near = |x: f64, (lo, hi): (f64, f64)| (x - lo).abs() < 0.05 || (x - hi).abs() < 0.05;
    if near(le, STEP_BOUNDS) {
        at_bounds.push("step".to_string());
    }
    if near(l0, INITIAL_BOUNDS) {
        at_bounds.push("initial".to_string());
    }
    let given = options.sigma_v.is_some();
    Ok((
        chosen,
        RowEvidence {
            sigma_v,
            step_factor,
            initial_factor,
            state_factor,
            log_evidence,
            criterion: options.criterion,
            chosen_by,
            gcv,
            evaluations: evaluations + 1,
            sigma_v_at_floor: !given && s_sq <= floor_sq * (1.0 + 1e-12),
            sigma_v_given: given,
            at_bounds,
            method: format!(
                "{}, {}; \
                 coordinate search (grid, then golden section) over log10 of the Sigma_eta factor in [{}, {}] and of the \
                 Sigma_theta0 factor in [{}, {}]",
                match options.criterion {
                    Criterion::Evidence => "type-II maximum likelihood, exact (Kalman prediction-error decomposition)",
                    Criterion::CrossValidation =>
                        "generalised cross-validation of the smoothed map (Kalman filter and disturbance smoother) for the prior's scales",
                },
                if given { "sigma_v as given" } else { "sigma_v profiled in closed form by the likelihood" },
                STEP_BOUNDS.0,
                STEP_BOUNDS.1,
                INITIAL_BOUNDS.0,
                INITIAL_BOUNDS.1
            ),
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::problem::SdpScaling;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// A depth-like row: x̄ = [1, t] (a constant and a ramp), y = relief + N(0, σ²).
    fn row_problem(n_t: usize, sigma: f64, seed: u64) -> (Problem, Vec<f64>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let truth: Vec<f64> = (0..n_t).map(|k| {
            let t = k as f64 * 0.15;
            0.5 * (0.3 * t).sin() + 0.2 * (1.1 * t).sin() + 0.02 * t
        }).collect();
        let y = Mat::from_fn(n_t, 1, |k, _| truth[k] + sigma * noise.sample(&mut rng));
        let nominal = Mat::from_fn(n_t, 2, |k, j| if j == 0 { 1.0 } else { 0.15 * k as f64 / 10.0 });
        let prior = Prior::random_walk(n_t, &[0.0, 0.0], &[0.0, 0.0], Mat::identity(2, 2), faer::Scale(1e-3) * Mat::<f64>::identity(2, 2));
        let p = Problem::new(
            nominal,
            y,
            MeasurementNoise::Blocks(PerStep::Constant(Mat::from_fn(1, 1, |_, _| 1e-2))),
            StateCovariance::Independent { blocks: PerStep::Constant(faer::Scale(1e-2) * Mat::<f64>::identity(2, 2)) },
            prior,
            false,
            SdpScaling::default(),
        )
        .unwrap();
        (p, truth)
    }

    /// The filter pass as written before [`RowModel`] held row-major arrays: every entry read
    /// from the problem's matrices, the scratch M h allocated per step. The reference of
    /// [`filter_pass`]'s arithmetic.
    fn direct_filter(problem: &Problem, m: &RowModel, a0: f64, a_eta: f64, a_r: f64, a_q: f64) -> Option<(usize, f64, f64)> {
        let Prior::RandomWalk { initial_cov, step_cov, .. } = &problem.prior else { unreachable!() };
        let h = &problem.nominal_state;
        let (n_t, n_x) = (h.nrows(), h.ncols());
        let mut d = vec![0.0; n_x];
        let mut p: Vec<f64> = (0..n_x * n_x).map(|i| a0 * initial_cov[(i / n_x, i % n_x)]).collect();
        let (mut n, mut logdet, mut quad) = (0usize, 0.0, 0.0);
        let mut ph = vec![0.0; n_x];
        let mut g = vec![0.0; n_x];
        for k in 0..n_t {
            if k > 0 {
                let s = step_cov.at(k - 1);
                for i in 0..n_x * n_x {
                    p[i] += a_eta * s[(i / n_x, i % n_x)];
                }
            }
            let e0 = m.innov[k];
            if !e0.is_finite() {
                continue;
            }
            let mut s_k = a_r * m.r[k] + a_q * m.q[k];
            let r_k = s_k;
            let mut e = e0;
            for i in 0..n_x {
                let mut v = 0.0;
                for j in 0..n_x {
                    v += p[i * n_x + j] * h[(k, j)];
                }
                ph[i] = v;
                s_k += h[(k, i)] * v;
                e -= h[(k, i)] * d[i];
            }
            if !(s_k > 0.0 && s_k.is_finite()) {
                return None;
            }
            n += 1;
            logdet += s_k.ln();
            quad += e * e / s_k;
            for i in 0..n_x {
                g[i] = ph[i] / s_k;
                d[i] += g[i] * e;
            }
            for i in 0..n_x {
                for j in 0..n_x {
                    p[i * n_x + j] -= g[i] * ph[j];
                }
            }
            let mut mh = vec![0.0; n_x];
            for i in 0..n_x {
                for j in 0..n_x {
                    mh[i] += p[i * n_x + j] * h[(k, j)];
                }
            }
            for i in 0..n_x {
                for j in 0..n_x {
                    p[i * n_x + j] += -mh[i] * g[j] + r_k * g[i] * g[j];
                }
            }
            for i in 0..n_x {
                for j in 0..i {
                    let v = 0.5 * (p[i * n_x + j] + p[j * n_x + i]);
                    p[i * n_x + j] = v;
                    p[j * n_x + i] = v;
                }
            }
        }
        Some((n, logdet, quad))
    }

    #[test]
    fn the_row_major_filter_gives_the_direct_filters_sums_bit_for_bit() {
        let (mut p, _) = row_problem(200, 0.05, 11);
        p.measurements[(17, 0)] = f64::NAN;
        p.measurements[(0, 0)] = f64::NAN;
        let bits = |v: Option<(usize, f64, f64)>| v.map(|(n, a, b)| (n, a.to_bits(), b.to_bits()));
        for varying in [false, true] {
            if varying {
                let Prior::RandomWalk { step_cov, .. } = &mut p.prior else { unreachable!() };
                *step_cov = PerStep::Varying((0..200).map(|k| Mat::from_fn(2, 2, |i, j| if i == j { 1e-3 * (1.0 + 0.01 * k as f64) } else { 1e-4 })).collect());
            }
            let m = row_model(&p).unwrap();
            for (a0, a_eta, a_r, a_q) in [(1.0, 1.0, 1.0, 1.0), (3.7e2, 1e-6, 1e2, 0.0), (1e-4, 5e3, 0.3, 2.0)] {
                let fast = filter_pass(&m, a0, a_eta, a_r, a_q, None);
                assert!(fast.is_some_and(|(n, _, _)| n == 198), "{fast:?}");
                assert_eq!(bits(fast), bits(direct_filter(&p, &m, a0, a_eta, a_r, a_q)), "varying {varying}, scales {a0} {a_eta} {a_r} {a_q}");
            }
        }
    }

    #[test]
    fn the_joseph_filter_matches_the_dense_gaussian_evidence() {
        // Small problem: y ~ N(H μ, H Σ_θ Hᵀ + R) with Σ_θ the random walk's covariance.
        let (p, _) = row_problem(12, 0.1, 3);
        let m = row_model(&p).unwrap();
        let n = 12;
        let cov = dense_covariance(&p);
        let llt = cov.llt(faer::Side::Lower).unwrap();
        let l = llt.L();
        let logdet: f64 = (0..n).map(|i| 2.0 * l[(i, i)].ln()).sum();
        use faer::linalg::solvers::Solve;
        let e = Mat::from_fn(n, 1, |k, _| m.innov[k]);
        let w = llt.solve(&e);
        let quad: f64 = (0..n).map(|k| e[(k, 0)] * w[(k, 0)]).sum();
        let dense = n as f64 * (2.0 * std::f64::consts::PI).ln() + logdet + quad;
        let kf = neg2_log_evidence(&p).unwrap();
        assert!((kf - dense).abs() < 1e-9 * dense.abs().max(1.0), "filter {kf} vs dense {dense}");
    }

    /// The row's covariance of y − x̄ᵀμ, densely: H Σ_θ Hᵀ + R (+ the state part q), with
    /// Cov(θ_j, θ_l) = Σ_θ0 + Σ_{k < min(j, l)} Σ_η,k.
    fn dense_covariance(p: &Problem) -> Mat<f64> {
        let m = row_model(p).unwrap();
        let (n, n_x) = (p.n_t(), p.n_x());
        let Prior::RandomWalk { initial_cov, step_cov, .. } = &p.prior else { unreachable!() };
        Mat::from_fn(n, n, |j, l| {
            let mut s = 0.0;
            for a in 0..n_x {
                for b in 0..n_x {
                    let mut c = initial_cov[(a, b)];
                    for k in 0..j.min(l) {
                        c += step_cov.at(k)[(a, b)];
                    }
                    s += m.h_row(j)[a] * c * m.h_row(l)[b];
                }
            }
            s + if j == l { m.r[j] + m.q[j] } else { 0.0 }
        })
    }

    #[test]
    fn the_gcv_score_matches_the_dense_hat_matrix() {
        // ŷ = Σ_s (Σ_s + R)⁻¹ ỹ, so ỹ − ŷ = R (Σ_s + R)⁻¹ ỹ and (I − H)_kk = R_k [(Σ_s + R)⁻¹]_kk.
        use faer::linalg::solvers::{DenseSolveCore, Solve};
        for (n, sigma, seed, gap) in [(15, 0.1, 3, None), (24, 0.02, 5, Some(7)), (30, 0.3, 6, Some(0))] {
            let (mut p, _) = row_problem(n, sigma, seed);
            if let Some(k) = gap {
                p.measurements[(k, 0)] = f64::NAN;
            }
            let m = row_model(&p).unwrap();
            let obs: Vec<usize> = (0..n).filter(|&k| m.innov[k].is_finite()).collect();
            let total = dense_covariance(&p);
            let sub = Mat::from_fn(obs.len(), obs.len(), |a, b| total[(obs[a], obs[b])]);
            let llt = sub.llt(faer::Side::Lower).unwrap();
            let inv = llt.inverse();
            let y = Mat::from_fn(obs.len(), 1, |a, _| m.innov[obs[a]]);
            let w = llt.solve(&y);
            let r = |a: usize| m.r[obs[a]] + m.q[obs[a]];
            let rss: f64 = (0..obs.len()).map(|a| (r(a) * w[(a, 0)]).powi(2)).sum();
            let trace: f64 = (0..obs.len()).map(|a| r(a) * inv[(a, a)]).sum();
            let dense = obs.len() as f64 * rss / (trace * trace);
            let kf = gcv_score(&p).unwrap();
            assert!((kf - dense).abs() < 1e-9 * dense, "n {n}, gap {gap:?}: filter {kf} vs dense {dense}");
        }
    }

    /// The smoothed map x̄_kᵀθ̂_k of a chosen row problem (the dual Kalman smoother: with Σ_x as
    /// small as the choice leaves it, the posterior mean the choice is about).
    fn smoothed_map(p: &Problem) -> Vec<f64> {
        let theta = crate::smoother::dual_kalman_smoother(p, &crate::control::Control::none()).unwrap();
        (0..p.n_t()).map(|k| (0..p.n_x()).map(|a| p.nominal_state[(k, a)] * theta[k * p.n_x() + a]).sum()).collect()
    }

    fn rms(a: &[f64], b: &[f64]) -> f64 {
        (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
    }

    /// A relief whose steps are positively correlated at the sample spacing (a sum of smooth
    /// octaves down to three samples), as the seabeds' relief is at the beam rate.
    fn smooth_relief_problem(n_t: usize, sigma: f64, seed: u64) -> (Problem, Vec<f64>) {
        let (mut p, _) = row_problem(n_t, 0.0, seed);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 100);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let phases: Vec<f64> = (0..6).map(|_| 6.283 * noise.sample(&mut rng)).collect();
        let truth: Vec<f64> = (0..n_t)
            .map(|k| {
                let t = k as f64 * 0.15;
                (0..6).map(|o| 0.6 * 0.5f64.powi(o) * (0.5 * 2f64.powi(o) * t + phases[o as usize]).sin()).sum()
            })
            .collect();
        for k in 0..n_t {
            p.measurements[(k, 0)] = truth[k] + sigma * noise.sample(&mut rng);
        }
        (p, truth)
    }

    #[test]
    fn cross_validation_maps_a_smooth_relief_closer_to_the_truth_than_the_likelihood() {
        // The case of issue 16: at σ = 0.1 the likelihood of the order-1 model takes the
        // correlated relief steps for less noise and its map follows the noise.
        let opts = |criterion| EvidenceOptions { sigma_v_floor: 1e-3, sigma_v: None, criterion };
        let (mut wins, mut ratio_sum, mut chosen_by_cv) = (0, 0.0, 0);
        for seed in 1..=6u64 {
            let (p, truth) = smooth_relief_problem(400, 0.1, seed);
            let (ml, _) = choose_row(&p, &opts(Criterion::Evidence)).unwrap();
            let (ml, ev_ml) = (ml, choose_row(&p, &opts(Criterion::Evidence)).unwrap().1);
            let (cv, ev) = choose_row(&p, &opts(Criterion::CrossValidation)).unwrap();
            assert_eq!(ev.criterion, Criterion::CrossValidation);
            assert!(ev.gcv.is_some_and(|g| g > 0.0));
            // The choice kept is never rougher than the likelihood's (the Σ_η ratio to σ_v²).
            let ratio = |e: &RowEvidence| e.step_factor / e.sigma_v.powi(2);
            assert!(ratio(&ev) <= ratio(&ev_ml) * (1.0 + 1e-9), "seed {seed}: {} > {}", ratio(&ev), ratio(&ev_ml));
            assert_eq!(ev_ml.chosen_by, Criterion::Evidence);
            let (e_ml, e_cv) = (rms(&smoothed_map(&ml), &truth), rms(&smoothed_map(&cv), &truth));
            wins += (e_cv < e_ml) as usize;
            chosen_by_cv += (ev.chosen_by == Criterion::CrossValidation) as usize;
            ratio_sum += e_cv / e_ml;
            // Whatever the criterion, the map must beat the raw samples (RMSE about σ).
            assert!(e_cv < 0.1, "seed {seed}: cross-validated map {e_cv:.4} not below the noise");
        }
        assert!(chosen_by_cv >= 5, "GCV's choice kept in {chosen_by_cv} of 6");
        assert!(wins >= 5 && ratio_sum / 6.0 < 0.95, "cross-validation better in {wins} of 6, mean ratio {:.3}", ratio_sum / 6.0);
    }

    /// Noise-free: the map reproduces the samples (within 3 mm here; σ_v need not reach its
    /// floor, GCV leaves a little smoothing on a relief this smooth: 13 mm with seed 11).
    #[test]
    fn without_noise_cross_validation_reproduces_the_samples() {
        let (p, truth) = smooth_relief_problem(500, 0.0, 11);
        let opts = EvidenceOptions { sigma_v_floor: 1e-3, sigma_v: None, criterion: Criterion::CrossValidation };
        let (chosen, ev) = choose_row(&p, &opts).unwrap();
        let e = rms(&smoothed_map(&chosen), &truth);
        assert!(e < 0.005, "map {e} m from the noise-free samples (sigma_v {})", ev.sigma_v);
    }

    #[test]
    fn missing_samples_are_skipped() {
        let (mut p, _) = row_problem(40, 0.05, 4);
        let full = neg2_log_evidence(&p).unwrap();
        p.measurements[(10, 0)] = f64::NAN;
        let gap = neg2_log_evidence(&p).unwrap();
        assert!(gap.is_finite() && gap != full);
    }

    #[test]
    fn the_evidence_peaks_near_the_true_sigma_v_over_seeds() {
        for (seed, sigma) in [(1u64, 0.05), (2, 0.1), (3, 0.2), (4, 0.05), (5, 0.1), (6, 0.3)] {
            let (p, _) = row_problem(1500, sigma, seed);
            let (_, ev) = choose_row(&p, &EvidenceOptions { sigma_v_floor: 1e-3, sigma_v: None, criterion: Criterion::Evidence }).unwrap();
            let rel = ev.sigma_v / sigma - 1.0;
            assert!(rel.abs() < 0.1, "seed {seed}, sigma {sigma}: chose {} ({:+.1} %)", ev.sigma_v, 100.0 * rel);
        }
    }

    #[test]
    fn without_noise_sigma_v_hits_its_floor() {
        let (p, _) = row_problem(600, 0.0, 7);
        let (chosen, ev) = choose_row(&p, &EvidenceOptions { sigma_v_floor: 1e-3, sigma_v: None, criterion: Criterion::Evidence }).unwrap();
        assert!(ev.sigma_v_at_floor, "sigma_v = {}", ev.sigma_v);
        assert_eq!(ev.sigma_v, 1e-3);
        assert!(ev.log_evidence.is_finite());
        // The chosen problem's Σ_x contribution is at most STATE_SHARE of σ_v².
        let m = row_model(&chosen).unwrap();
        assert!(m.q.iter().all(|q| *q <= STATE_SHARE * 1e-6 * (1.0 + 1e-9)));
    }

    #[test]
    fn a_given_sigma_v_is_kept() {
        let (p, _) = row_problem(300, 0.1, 8);
        let (_, ev) = choose_row(&p, &EvidenceOptions { sigma_v_floor: 1e-3, sigma_v: Some(0.25), criterion: Criterion::Evidence }).unwrap();
        assert_eq!(ev.sigma_v, 0.25);
        assert!(ev.sigma_v_given && !ev.sigma_v_at_floor);
    }

    #[test]
    fn the_chosen_scales_maximise_the_evidence_locally() {
        let (p, _) = row_problem(400, 0.1, 9);
        let (chosen, ev) = choose_row(&p, &EvidenceOptions { sigma_v_floor: 1e-3, sigma_v: None, criterion: Criterion::Evidence }).unwrap();
        let at = |sv: f64, fs: f64, fi: f64| -0.5 * neg2_log_evidence(&rescaled_row(&p, sv, fs, fi, ev.state_factor)).unwrap();
        let best = at(ev.sigma_v, ev.step_factor, ev.initial_factor);
        assert!((best - ev.log_evidence).abs() < 1e-6 * best.abs());
        assert!((-0.5 * neg2_log_evidence(&chosen).unwrap() - best).abs() < 1e-9 * best.abs());
        for (dv, ds, di) in [(1.1, 1.0, 1.0), (0.9, 1.0, 1.0), (1.0, 2.0, 1.0), (1.0, 0.5, 1.0)] {
            let other = at(ev.sigma_v * dv, ev.step_factor * ds, ev.initial_factor * di);
            assert!(other <= best + 1e-6, "({dv}, {ds}, {di}): {other} > {best}");
        }
    }

    #[test]
    fn unsupported_problems_say_why() {
        let (mut p, _) = row_problem(20, 0.1, 1);
        p.estimate_bias = true;
        let e = choose_row(&p, &EvidenceOptions { sigma_v_floor: 1e-3, sigma_v: None, criterion: Criterion::Evidence }).unwrap_err();
        assert!(e.to_string().contains("bias"), "{e}");
    }
}
