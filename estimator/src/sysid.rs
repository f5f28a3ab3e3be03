//! Vehicle-model identification from input/state data (issue 5, "Vehicle model").
//!
//! The discrete model is x_{k+1} = A x_k + B u_k with x = [x y z vx vy vz] (world positions and
//! world velocities) and u the inputs (velocity commands, e.g. surge / heave / yaw-rate
//! references, or thruster commands). Two structures:
//!
//! - **grey box** ([`ModelStructure::GreyBox`]): positions integrate velocities,
//!   `A = [[I, dt·I], [0, A_v]]`, `B = [[0], [B_v]]`, with A_v 3×3 and B_v 3×n_u free:
//!   9 + 3·n_u parameters (18 with 3 inputs, the thesis' count).
//! - **black box** ([`ModelStructure::BlackBox`]): the full state-space model with 6 states,
//!   n_u inputs and 3 outputs (the positions), D = 0 and no disturbance model, as a
//!   `ssest`-style fit counts it: A 6×6 (36) + B 6×n_u (18 with 3 inputs) + the output map
//!   C 3×6 (18) = **72 parameters** with 3 inputs. The state basis is fixed to the measured
//!   [x y z vx vy vz] (the data contain the whole state), so A and B can be used by SDP-GD
//!   directly; C maps the state to the position outputs (≈ [I 0] on good data) and is reported.
//!
//! Identification is in two steps:
//! 1. **prediction error, one step** (linear least squares): regress x_{k+1} (or, for the grey
//!    box, the velocity part v_{k+1}) on [x_k; u_k] over the steps where all are finite;
//! 2. **simulation-error refinement**: Levenberg–Marquardt on the free-run simulation error
//!    (the model simulated from the first measured state with the measured inputs, compared
//!    with every measured state, each channel scaled by its spread), central-difference
//!    Jacobian, bounded iterations; a step is only accepted if it lowers the cost, so the
//!    refinement never ends worse than the least-squares start.
//!
//! The report gives, per state channel, fit % (NRMSE, `100·(1 − ‖y − ŷ‖/‖y − mean y‖)`) and
//! RMSE of the free-run simulation on the identification data and on validation data (thesis
//! Tables 5-1 and 5-2), the one-step fit, and the spectral radius of A (and, for the grey box,
//! of A_v: the integrator modes of the positions make ρ(A) ≥ 1 by construction, so stability of
//! the grey box means ρ(A_v) < 1).

use faer::Mat;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Names of the six model states, in order.
pub const STATE_NAMES: [&str; 6] = ["x", "y", "z", "vx", "vy", "vz"];

/// Which model structure to identify.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelStructure {
    /// Positions integrate velocities; A_v (3×3) and B_v (3×n_u) free.
    GreyBox,
    /// A (6×6), B (6×n_u) and the position output map C (3×6) free.
    BlackBox,
}

impl ModelStructure {
    /// Number of free parameters with `n_u` inputs (18 and 72 with 3 inputs).
    pub fn parameter_count(self, n_u: usize) -> usize {
        match self {
            ModelStructure::GreyBox => 9 + 3 * n_u,
            ModelStructure::BlackBox => 36 + 6 * n_u + 18,
        }
    }
}

/// Identification data: measured states and inputs at a uniform sample time.
#[derive(Clone, Debug, PartialEq)]
pub struct IdData {
    /// x_k, N × 6 ([x y z vx vy vz], world frame); NaN = missing (left out of the fits).
    pub states: Mat<f64>,
    /// u_k, N × n_u; must be finite (the simulation needs every input).
    pub inputs: Mat<f64>,
    /// Sample time, s.
    pub dt: f64,
}

impl IdData {
    /// Split into the first `fraction` of the samples (identification) and the rest
    /// (validation), e.g. `split(0.7)`.
    pub fn split(&self, fraction: f64) -> Result<(IdData, IdData), SysIdError> {
        if !(fraction > 0.0 && fraction < 1.0) {
            return Err(SysIdError::Invalid { field: "validation_fraction".into(), reason: "must be in (0, 1)".into() });
        }
        let n = self.states.nrows();
        let n_id = ((n as f64) * fraction).round() as usize;
        let n_id = n_id.clamp(1, n.saturating_sub(1).max(1));
        let part = |a: usize, b: usize| IdData {
            states: Mat::from_fn(b - a, self.states.ncols(), |i, j| self.states[(a + i, j)]),
            inputs: Mat::from_fn(b - a, self.inputs.ncols(), |i, j| self.inputs[(a + i, j)]),
            dt: self.dt,
        };
        Ok((part(0, n_id), part(n_id, n)))
    }
}

/// Options of [`identify`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdOptions {
    /// Structure to identify.
    pub structure: ModelStructure,
    /// Run the simulation-error refinement after least squares (default true).
    pub refine: bool,
    /// Levenberg–Marquardt iteration cap (default 50).
    pub max_iterations: usize,
    /// Stop when the relative cost decrease of an accepted step is below this (default 1e-10).
    pub tolerance: f64,
}

impl Default for IdOptions {
    fn default() -> Self {
        IdOptions { structure: ModelStructure::GreyBox, refine: true, max_iterations: 50, tolerance: 1e-10 }
    }
}

/// Fit of a model to data, per channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitReport {
    /// Channel names (the states).
    pub channels: Vec<String>,
    /// Fit % (NRMSE) per channel: 100·(1 − ‖y − ŷ‖/‖y − mean y‖); NaN for a constant channel.
    pub fit_percent: Vec<f64>,
    /// Root-mean-square error per channel, in the channel's unit.
    pub rmse: Vec<f64>,
    /// Samples compared (finite pairs, the first channel's count).
    pub samples: usize,
}

/// What the simulation-error refinement did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefinementReport {
    /// Levenberg–Marquardt iterations (accepted or not).
    pub iterations: usize,
    /// Scaled simulation-error cost (sum of squares) at the least-squares start and at the end.
    pub cost_initial: f64,
    pub cost_final: f64,
    /// Whether it stopped on the tolerance or because no damped step lowers the cost any more
    /// (a local minimum to machine precision), rather than on the iteration cap.
    pub converged: bool,
}

/// The identification report (thesis Tables 5-1 and 5-2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IdentificationReport {
    pub structure: ModelStructure,
    /// Free parameters (18 grey box / 72 black box with 3 inputs).
    pub parameters: usize,
    /// Sample time, s.
    pub dt: f64,
    /// Free-run simulation fit on the identification data.
    pub identification: FitReport,
    /// Free-run simulation fit on the validation data, when given.
    pub validation: Option<FitReport>,
    /// One-step-ahead prediction fit on the identification data.
    pub one_step: FitReport,
    /// Spectral radius ρ(A).
    pub spectral_radius: f64,
    /// Spectral radius of the velocity block A_v (grey box).
    pub velocity_spectral_radius: Option<f64>,
    /// Stable: ρ(A_v) < 1 for the grey box (positions integrate by design), ρ(A) ≤ 1 + 1e-9
    /// for the black box (integrator modes allowed, nothing growing).
    pub stable: bool,
    /// The refinement step, when run.
    pub refinement: Option<RefinementReport>,
}

/// An identified model.
#[derive(Clone, Debug, PartialEq)]
pub struct IdentifiedModel {
    /// A, 6×6.
    pub A: Mat<f64>,
    /// B, 6×n_u.
    pub B: Mat<f64>,
    /// The position output map C (3×6) of the black box; `None` for the grey box (C = [I 0]).
    pub C: Option<Mat<f64>>,
    pub report: IdentificationReport,
}

/// Identification input that cannot be used.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum SysIdError {
    #[error("`{field}` must be {expected}, found {found}")]
    Shape { field: String, expected: String, found: String },
    #[error("`{field}`: needs at least {needed} usable samples, found {found}")]
    TooFewSamples { field: String, needed: usize, found: usize },
    #[error("`{field}`: {reason}")]
    Invalid { field: String, reason: String },
}

impl SysIdError {
    /// The field the error is about.
    pub fn field(&self) -> &str {
        match self {
            SysIdError::Shape { field, .. } | SysIdError::TooFewSamples { field, .. } | SysIdError::Invalid { field, .. } => {
                field
            }
        }
    }
}

/// Spectral radius max |λ_i(A)| of a square matrix (NaN if the eigenvalue solver fails).
pub fn spectral_radius(A: &Mat<f64>) -> f64 {
    if A.nrows() == 0 {
        return 0.0;
    }
    match A.eigenvalues() {
        Ok(ev) => ev.iter().map(|z| (z.re * z.re + z.im * z.im).sqrt()).fold(0.0, f64::max),
        Err(_) => f64::NAN,
    }
}

/// Free-run simulation x̂_0 = `x0`, x̂_{k+1} = A x̂_k + B u_k over the rows of `inputs`
/// (N × n_u); returns N × n_x (row k = x̂_k; the last input row is unused).
pub fn simulate(A: &Mat<f64>, B: &Mat<f64>, x0: &[f64], inputs: &Mat<f64>) -> Mat<f64> {
    let (n, n_x, n_u) = (inputs.nrows(), A.nrows(), inputs.ncols());
    let mut x = Mat::zeros(n, n_x);
    if n == 0 {
        return x;
    }
    for j in 0..n_x {
        x[(0, j)] = x0[j];
    }
    for k in 0..n - 1 {
        for i in 0..n_x {
            let mut s = 0.0;
            for j in 0..n_x {
                s += A[(i, j)] * x[(k, j)];
            }
            for j in 0..n_u {
                s += B[(i, j)] * inputs[(k, j)];
            }
            x[(k + 1, i)] = s;
        }
    }
    x
}

/// Fit % (NRMSE) and RMSE per column of `measured` against `model` (same shape), over the rows
/// where both are finite. A column with no spread gets fit NaN.
pub fn fit_report(measured: &Mat<f64>, model: &Mat<f64>, channels: &[&str]) -> FitReport {
    let n_c = measured.ncols();
    let mut fit_percent = Vec::with_capacity(n_c);
    let mut rmse = Vec::with_capacity(n_c);
    let mut samples = 0;
    for c in 0..n_c {
        let pairs: Vec<(f64, f64)> = (0..measured.nrows())
            .map(|k| (measured[(k, c)], model[(k, c)]))
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .collect();
        if c == 0 {
            samples = pairs.len();
        }
        if pairs.is_empty() {
            fit_percent.push(f64::NAN);
            rmse.push(f64::NAN);
            continue;
        }
        let mean = pairs.iter().map(|p| p.0).sum::<f64>() / pairs.len() as f64;
        let err: f64 = pairs.iter().map(|p| (p.0 - p.1).powi(2)).sum::<f64>();
        let spread: f64 = pairs.iter().map(|p| (p.0 - mean).powi(2)).sum::<f64>();
        rmse.push((err / pairs.len() as f64).sqrt());
        fit_percent.push(if spread > 0.0 { 100.0 * (1.0 - (err / spread).sqrt()) } else { f64::NAN });
    }
    FitReport { channels: channels.iter().map(|s| s.to_string()).collect(), fit_percent, rmse, samples }
}

fn check_data(data: &IdData, field: &str) -> Result<(), SysIdError> {
    let n = data.states.nrows();
    if data.states.ncols() != 6 {
        return Err(SysIdError::Shape {
            field: format!("{field}.states"),
            expected: "N x 6 ([x y z vx vy vz])".into(),
            found: format!("{}x{}", n, data.states.ncols()),
        });
    }
    if data.inputs.nrows() != n {
        return Err(SysIdError::Shape {
            field: format!("{field}.inputs"),
            expected: format!("{n} rows (one per state sample)"),
            found: format!("{} rows", data.inputs.nrows()),
        });
    }
    if data.inputs.ncols() == 0 {
        return Err(SysIdError::Shape { field: format!("{field}.inputs"), expected: "at least one column".into(), found: "0 columns".into() });
    }
    if !(data.dt.is_finite() && data.dt > 0.0) {
        return Err(SysIdError::Invalid { field: format!("{field}.dt"), reason: "must be a positive number of seconds".into() });
    }
    for k in 0..n {
        for j in 0..data.inputs.ncols() {
            if !data.inputs[(k, j)].is_finite() {
                return Err(SysIdError::Invalid {
                    field: format!("{field}.inputs[{k}][{j}]"),
                    reason: "missing or non-finite; the simulation needs every input (trim the data)".into(),
                });
            }
        }
        for j in 0..6 {
            if data.states[(k, j)].is_infinite() {
                return Err(SysIdError::Invalid { field: format!("{field}.states[{k}][{j}]"), reason: "infinite (use NaN for missing)".into() });
            }
        }
    }
    Ok(())
}

fn row_finite(m: &Mat<f64>, k: usize) -> bool {
    (0..m.ncols()).all(|j| m[(k, j)].is_finite())
}

/// Ridge-stabilised least squares: the `p`-column coefficient matrix Θ (p × q) minimising
/// ‖Y − Φ Θ‖² + λ‖D Θ‖², with columns scaled to unit RMS and λ = 1e-10 (it only matters for
/// regressors without excitation, e.g. an input that never changes, whose coefficient goes to 0).
fn least_squares(phi: &Mat<f64>, y: &Mat<f64>) -> Mat<f64> {
    use faer::linalg::solvers::Solve;
    let (n, p, q) = (phi.nrows(), phi.ncols(), y.ncols());
    let scale: Vec<f64> = (0..p)
        .map(|j| {
            let s = ((0..n).map(|k| phi[(k, j)].powi(2)).sum::<f64>() / n.max(1) as f64).sqrt();
            if s > 0.0 { s } else { 1.0 }
        })
        .collect();
    let mut g = Mat::from_fn(p, p, |a, b| (0..n).map(|k| phi[(k, a)] * phi[(k, b)]).sum::<f64>() / (scale[a] * scale[b] * n as f64));
    for a in 0..p {
        g[(a, a)] += 1e-10;
    }
    let rhs = Mat::from_fn(p, q, |a, c| (0..n).map(|k| phi[(k, a)] * y[(k, c)]).sum::<f64>() / (scale[a] * n as f64));
    let sol = match g.llt(faer::Side::Lower) {
        Ok(l) => l.solve(&rhs),
        Err(_) => g.partial_piv_lu().solve(&rhs),
    };
    Mat::from_fn(p, q, |a, c| sol[(a, c)] / scale[a])
}

struct Layout {
    structure: ModelStructure,
    n_u: usize,
    dt: f64,
}

impl Layout {
    fn n_params(&self) -> usize {
        self.structure.parameter_count(self.n_u)
    }
    /// (A, B, C) from the parameter vector.
    fn unpack(&self, p: &[f64]) -> (Mat<f64>, Mat<f64>, Option<Mat<f64>>) {
        let n_u = self.n_u;
        match self.structure {
            ModelStructure::GreyBox => {
                let mut A = Mat::zeros(6, 6);
                let mut B = Mat::zeros(6, n_u);
                for i in 0..3 {
                    A[(i, i)] = 1.0;
                    A[(i, 3 + i)] = self.dt;
                    for j in 0..3 {
                        A[(3 + i, 3 + j)] = p[i * 3 + j];
                    }
                    for j in 0..n_u {
                        B[(3 + i, j)] = p[9 + i * n_u + j];
                    }
                }
                (A, B, None)
            }
            ModelStructure::BlackBox => {
                let A = Mat::from_fn(6, 6, |i, j| p[i * 6 + j]);
                let B = Mat::from_fn(6, n_u, |i, j| p[36 + i * n_u + j]);
                let o = 36 + 6 * n_u;
                let C = Mat::from_fn(3, 6, |i, j| p[o + i * 6 + j]);
                (A, B, Some(C))
            }
        }
    }
    /// The RMS of the regressor each parameter multiplies (for finite-difference steps).
    fn regressor_rms(&self, data: &IdData) -> Vec<f64> {
        let n = data.states.nrows().max(1);
        let rms = |m: &Mat<f64>, j: usize| {
            let v: Vec<f64> = (0..m.nrows()).map(|k| m[(k, j)]).filter(|v| v.is_finite()).collect();
            let r = (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
            if r > 0.0 { r } else { 1.0 }
        };
        let _ = n;
        let n_u = self.n_u;
        let mut out = Vec::with_capacity(self.n_params());
        match self.structure {
            ModelStructure::GreyBox => {
                for _i in 0..3 {
                    for j in 0..3 {
                        out.push(rms(&data.states, 3 + j));
                    }
                }
                for _i in 0..3 {
                    for j in 0..n_u {
                        out.push(rms(&data.inputs, j));
                    }
                }
            }
            ModelStructure::BlackBox => {
                for _i in 0..6 {
                    for j in 0..6 {
                        out.push(rms(&data.states, j));
                    }
                }
                for _i in 0..6 {
                    for j in 0..n_u {
                        out.push(rms(&data.inputs, j));
                    }
                }
                for _i in 0..3 {
                    for j in 0..6 {
                        out.push(rms(&data.states, j));
                    }
                }
            }
        }
        out
    }
}

/// The first row with a complete measured state (the simulation's start).
fn first_complete(states: &Mat<f64>) -> Option<usize> {
    (0..states.nrows()).find(|&k| row_finite(states, k))
}

/// Channel scales for the simulation-error cost: the spread (std) of each state channel,
/// or 1 when it has none.
fn channel_scales(states: &Mat<f64>) -> [f64; 6] {
    let mut s = [1.0; 6];
    for (j, sj) in s.iter_mut().enumerate() {
        let v: Vec<f64> = (0..states.nrows()).map(|k| states[(k, j)]).filter(|v| v.is_finite()).collect();
        if v.len() > 1 {
            let m = v.iter().sum::<f64>() / v.len() as f64;
            let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt();
            if sd > 1e-9 {
                *sj = sd;
            }
        }
    }
    s
}

/// Scaled free-run simulation residuals (states, and for the black box the position outputs).
fn sim_residuals(layout: &Layout, p: &[f64], data: &IdData, start: usize, scales: &[f64; 6]) -> Vec<f64> {
    let (A, B, C) = layout.unpack(p);
    let n = data.states.nrows();
    let x0: Vec<f64> = (0..6).map(|j| data.states[(start, j)]).collect();
    let inputs = Mat::from_fn(n - start, data.inputs.ncols(), |k, j| data.inputs[(start + k, j)]);
    let sim = simulate(&A, &B, &x0, &inputs);
    let mut r = Vec::with_capacity((n - start) * 9);
    for k in 0..n - start {
        for j in 0..6 {
            let m = data.states[(start + k, j)];
            if m.is_finite() {
                r.push((m - sim[(k, j)]) / scales[j]);
            }
        }
        if let Some(C) = &C {
            for i in 0..3 {
                let m = data.states[(start + k, i)];
                if m.is_finite() {
                    let y: f64 = (0..6).map(|j| C[(i, j)] * sim[(k, j)]).sum();
                    r.push((m - y) / scales[i]);
                }
            }
        }
    }
    r
}

fn sum_sq(r: &[f64]) -> f64 {
    let s: f64 = r.iter().map(|v| v * v).sum();
    if s.is_finite() { s } else { f64::INFINITY }
}

/// Levenberg–Marquardt on the simulation error with a central-difference Jacobian.
fn refine(layout: &Layout, p0: Vec<f64>, data: &IdData, start: usize, options: &IdOptions) -> (Vec<f64>, RefinementReport) {
    use faer::linalg::solvers::Solve;
    let scales = channel_scales(&data.states);
    let reg = layout.regressor_rms(data);
    let n_p = p0.len();
    let mut p = p0;
    let mut r = sim_residuals(layout, &p, data, start, &scales);
    let mut cost = sum_sq(&r);
    let cost_initial = cost;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut converged = false;
    if !cost.is_finite() {
        return (p, RefinementReport { iterations: 0, cost_initial, cost_final: cost, converged: false });
    }
    'outer: while iterations < options.max_iterations {
        iterations += 1;
        // Jacobian of the residuals, m × n_p.
        let m = r.len();
        let mut jac = Mat::<f64>::zeros(m, n_p);
        for i in 0..n_p {
            let h = 1e-6 * p[i].abs().max(1.0 / reg[i]);
            let mut pp = p.clone();
            pp[i] += h;
            let rp = sim_residuals(layout, &pp, data, start, &scales);
            pp[i] -= 2.0 * h;
            let rm = sim_residuals(layout, &pp, data, start, &scales);
            for a in 0..m {
                jac[(a, i)] = (rp[a] - rm[a]) / (2.0 * h);
            }
        }
        let jtj = jac.transpose() * &jac;
        let rv = Mat::from_fn(m, 1, |a, _| r[a]);
        let jtr = jac.transpose() * &rv;
        if (0..n_p).all(|i| !jtr[(i, 0)].is_finite()) {
            break;
        }
        loop {
            let mut g = jtj.clone();
            for i in 0..n_p {
                g[(i, i)] += lambda * jtj[(i, i)].max(1e-12);
            }
            let step = match g.llt(faer::Side::Lower) {
                Ok(l) => l.solve(&jtr),
                Err(_) => g.partial_piv_lu().solve(&jtr),
            };
            // J = ∂r/∂p; the damped Gauss–Newton step is δ = −(JᵀJ + λ diag JᵀJ)⁻¹ Jᵀ r.
            let cand: Vec<f64> = (0..n_p).map(|i| p[i] - step[(i, 0)]).collect();
            let rc = sim_residuals(layout, &cand, data, start, &scales);
            let cc = sum_sq(&rc);
            if cc < cost {
                let rel = (cost - cc) / cost.max(1e-300);
                p = cand;
                r = rc;
                cost = cc;
                lambda = (lambda / 3.0).max(1e-12);
                if rel < options.tolerance {
                    converged = true;
                    break 'outer;
                }
                break;
            }
            lambda *= 4.0;
            if lambda > 1e12 {
                // No step lowers the cost: a local minimum to machine precision.
                converged = true;
                break 'outer;
            }
        }
    }
    (p, RefinementReport { iterations, cost_initial, cost_final: cost, converged })
}

/// Identify a model from `data` (prediction-error least squares, then, if `options.refine`,
/// the simulation-error refinement), scoring it on `validation` too when given.
pub fn identify(data: &IdData, validation: Option<&IdData>, options: &IdOptions) -> Result<IdentifiedModel, SysIdError> {
    check_data(data, "data")?;
    if let Some(v) = validation {
        check_data(v, "validation")?;
        if v.inputs.ncols() != data.inputs.ncols() {
            return Err(SysIdError::Shape {
                field: "validation.inputs".into(),
                expected: format!("{} columns (as the identification data)", data.inputs.ncols()),
                found: format!("{} columns", v.inputs.ncols()),
            });
        }
        if (v.dt - data.dt).abs() > 1e-9 * data.dt {
            return Err(SysIdError::Invalid { field: "validation.dt".into(), reason: format!("must equal the identification data's dt {}", data.dt) });
        }
    }
    if options.max_iterations > 10_000 {
        return Err(SysIdError::Invalid { field: "max_iterations".into(), reason: "at most 10000".into() });
    }
    let n_u = data.inputs.ncols();
    let layout = Layout { structure: options.structure, n_u, dt: data.dt };
    let n = data.states.nrows();
    // One-step regression rows: k with x_k, x_{k+1} complete.
    let rows: Vec<usize> = (0..n.saturating_sub(1)).filter(|&k| row_finite(&data.states, k) && row_finite(&data.states, k + 1)).collect();
    let n_reg = match options.structure {
        ModelStructure::GreyBox => 3 + n_u,
        ModelStructure::BlackBox => 6 + n_u,
    };
    let needed = n_reg + 2;
    if rows.len() < needed {
        return Err(SysIdError::TooFewSamples { field: "data.states".into(), needed, found: rows.len() });
    }
    let mut p = vec![0.0; layout.n_params()];
    match options.structure {
        ModelStructure::GreyBox => {
            let phi = Mat::from_fn(rows.len(), 3 + n_u, |r, c| {
                let k = rows[r];
                if c < 3 { data.states[(k, 3 + c)] } else { data.inputs[(k, c - 3)] }
            });
            let y = Mat::from_fn(rows.len(), 3, |r, c| data.states[(rows[r] + 1, 3 + c)]);
            let th = least_squares(&phi, &y); // (3+n_u) × 3, column i = output v_i
            for i in 0..3 {
                for j in 0..3 {
                    p[i * 3 + j] = th[(j, i)];
                }
                for j in 0..n_u {
                    p[9 + i * n_u + j] = th[(3 + j, i)];
                }
            }
        }
        ModelStructure::BlackBox => {
            let phi = Mat::from_fn(rows.len(), 6 + n_u, |r, c| {
                let k = rows[r];
                if c < 6 { data.states[(k, c)] } else { data.inputs[(k, c - 6)] }
            });
            let y = Mat::from_fn(rows.len(), 6, |r, c| data.states[(rows[r] + 1, c)]);
            let th = least_squares(&phi, &y);
            for i in 0..6 {
                for j in 0..6 {
                    p[i * 6 + j] = th[(j, i)];
                }
                for j in 0..n_u {
                    p[36 + i * n_u + j] = th[(6 + j, i)];
                }
            }
            // Output map: positions on the state, over the complete rows.
            let full: Vec<usize> = (0..n).filter(|&k| row_finite(&data.states, k)).collect();
            let phx = Mat::from_fn(full.len(), 6, |r, c| data.states[(full[r], c)]);
            let yx = Mat::from_fn(full.len(), 3, |r, c| data.states[(full[r], c)]);
            let tc = least_squares(&phx, &yx);
            let o = 36 + 6 * n_u;
            for i in 0..3 {
                for j in 0..6 {
                    p[o + i * 6 + j] = tc[(j, i)];
                }
            }
        }
    }
    let start = first_complete(&data.states).ok_or_else(|| SysIdError::TooFewSamples { field: "data.states".into(), needed: 1, found: 0 })?;
    let refinement = if options.refine {
        let (pr, rep) = refine(&layout, p, data, start, options);
        p = pr;
        Some(rep)
    } else {
        None
    };
    let (A, B, C) = layout.unpack(&p);
    let score = |d: &IdData| -> Option<FitReport> {
        let s = first_complete(&d.states)?;
        let x0: Vec<f64> = (0..6).map(|j| d.states[(s, j)]).collect();
        let inputs = Mat::from_fn(d.states.nrows() - s, n_u, |k, j| d.inputs[(s + k, j)]);
        let sim = simulate(&A, &B, &x0, &inputs);
        let meas = Mat::from_fn(d.states.nrows() - s, 6, |k, j| d.states[(s + k, j)]);
        Some(fit_report(&meas, &sim, &STATE_NAMES))
    };
    let identification = score(data).expect("a complete row exists");
    let validation_fit = match validation {
        Some(v) => Some(score(v).ok_or_else(|| SysIdError::TooFewSamples { field: "validation.states".into(), needed: 1, found: 0 })?),
        None => None,
    };
    // One-step prediction on the identification data.
    let mut pred = Mat::from_fn(n, 6, |_, _| f64::NAN);
    for k in 0..n.saturating_sub(1) {
        if row_finite(&data.states, k) {
            for i in 0..6 {
                let mut s = 0.0;
                for j in 0..6 {
                    s += A[(i, j)] * data.states[(k, j)];
                }
                for j in 0..n_u {
                    s += B[(i, j)] * data.inputs[(k, j)];
                }
                pred[(k + 1, i)] = s;
            }
        }
    }
    let one_step = fit_report(&data.states, &pred, &STATE_NAMES);
    let rho = spectral_radius(&A);
    let (rho_v, stable) = match options.structure {
        ModelStructure::GreyBox => {
            let Av = Mat::from_fn(3, 3, |i, j| A[(3 + i, 3 + j)]);
            let r = spectral_radius(&Av);
            (Some(r), r < 1.0)
        }
        ModelStructure::BlackBox => (None, rho <= 1.0 + 1e-9),
    };
    Ok(IdentifiedModel {
        A,
        B,
        C,
        report: IdentificationReport {
            structure: options.structure,
            parameters: layout.n_params(),
            dt: data.dt,
            identification,
            validation: validation_fit,
            one_step,
            spectral_radius: rho,
            velocity_spectral_radius: rho_v,
            stable,
            refinement,
        },
    })
}
