//! Vehicle-model identification from input/state data (issue 5, "Vehicle model").
//!
//! The discrete model is x_{k+1} = A x_k + B u_k with x = [x y z vx vy vz] (world positions and
//! velocities) and u the inputs (velocity commands, e.g. surge / heave / yaw-rate references, or
//! thruster commands). Two structures:
//!
//! - **grey box** ([`ModelStructure::GreyBox`]): positions integrate velocities,
//!   `A = [[I, dt·I], [0, A_v]]`, `B = [[0], [B_v]]`, with A_v 3×3 and B_v 3×n_u free:
//!   9 + 3·n_u parameters (18 with 3 inputs, the thesis' count).
//! - **black box** ([`ModelStructure::BlackBox`]): the full state-space model with 6 states,
//!   n_u inputs and 3 outputs (the positions), D = 0 and no disturbance model, as a
//!   `ssest`-style fit counts it: A 6×6 (36) + B 6×n_u (18 with 3 inputs) + the output map
//!   C 3×6 (18) = **72 parameters** with 3 inputs. The state basis is fixed to the measured
//!   state (the data contain the whole state), so A and B can be used by SDP-GD directly;
//!   C maps the state to the position outputs (≈ [I 0] on good data) and is reported.
//!
//! ## Velocity frame
//!
//! A vehicle's velocity dynamics are linear (to first order) in its own frame, not in the world
//! frame: a surge command moves a vehicle heading east along east, and one pitched nose-down
//! partly downwards. A 6-state linear model in world velocities is only valid while the attitude
//! stays where it was identified (the thesis' straight runs). When the data carry the attitude
//! (roll, pitch, yaw; [`IdData::attitude`]), the velocities are identified in the **body frame**
//! ([`VelocityFrame::Body`], where the DVL measures and the commands act): ν_k = R_kᵀ v_k with
//! R_k = R(φ_k, θ_k, ψ_k) ([`crate::preprocess::rotation_body_to_world`]). The model then reads,
//! with ξ_k = [p_k, ν_k],
//!
//! ```text
//!   z_k     = A ξ_k + B u_k
//!   p_{k+1} = p_k + R_k (z_k[p] − p_k)      (the position increment is turned to the world)
//!   ν_{k+1} = z_k[ν]
//! ```
//!
//! which for the grey box is dead reckoning, p_{k+1} = p_k + dt R_k ν_k, and with a level,
//! north-pointing attitude is exactly the world-frame model. [`simulate_in_frame`] runs it (the
//! measured attitude is an exogenous signal, as in dead reckoning) and returns world states, so
//! fits are reported on the same world channels in both frames. Without an attitude the world
//! frame is used.
//!
//! ## Steps
//!
//! 1. **prediction error, one step** (linear least squares): regress ξ_{k+1} (for the position
//!    rows of the black box, p_k + R_kᵀ(p_{k+1} − p_k); for the grey box only the velocity
//!    part) on [ξ_k; u_k] over the steps where all are finite;
//! 2. **simulation-error refinement**: Levenberg–Marquardt on the free-run simulation error
//!    (the model simulated from the first measured state with the measured inputs, compared
//!    with every measured state, each channel scaled by its spread), central-difference
//!    Jacobian, bounded iterations; a step is only accepted if it lowers the cost, so the
//!    refinement never ends worse than its start.
//!
//! **Stability** ([`IdOptions::enforce_stability`], on by default, like `ssest`'s stability
//! enforcement): a model whose free run grows cannot serve as SDP-GD's nominal model over a
//! long horizon. The grey box must have ρ(A_v) < 1; the black box ρ(A) ≤ 1 + 10⁻⁶ (the position
//! integrators sit at 1; nothing may grow). An unstable least-squares grey box is scaled into
//! the stable set (A_v·(1 − 10⁻³)/ρ(A_v)); the refinement starts from that or from the
//! static-gain model (A_v = 0, B_v by least squares of ν_{k+1} on u_k: a velocity loop that
//! settles within one sample, where ν_k ≈ u_k makes the one-step regression ill-posed),
//! whichever simulates closer to the data; the black box starts from the
//! better (lower simulation error) of its least-squares estimate, when stable, and the refined
//! grey box written as a black box; refinement steps that leave the stable set are rejected.
//! So the black box never fits the identification data worse than the grey box.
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

/// The frame the velocity states are identified in (see the module doc, "Velocity frame").
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VelocityFrame {
    /// World velocities [vx vy vz]: valid while the attitude stays where it was identified.
    #[default]
    World,
    /// Body-frame velocities ν = R_kᵀ v (R_k from roll, pitch, yaw); the position increment is
    /// turned to the world by R_k.
    Body,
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
    /// Attitude [roll, pitch, yaw] (rad, ZYX, [`crate::preprocess::rotation_body_to_world`]),
    /// N rows, all finite; when given the velocities are identified in the body frame
    /// ([`VelocityFrame::Body`]).
    pub attitude: Option<Vec<[f64; 3]>>,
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
            attitude: self.attitude.as_ref().map(|h| h[a..b].to_vec()),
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
    /// Keep the model stable (module doc, "Stability"; default true). With false, the
    /// least-squares estimate and the refinement are unconstrained (an unstable fit is reported).
    pub enforce_stability: bool,
}

impl Default for IdOptions {
    fn default() -> Self {
        IdOptions { structure: ModelStructure::GreyBox, refine: true, max_iterations: 50, tolerance: 1e-10, enforce_stability: true }
    }
}

/// Where the simulation-error refinement started.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelStart {
    /// The one-step least-squares estimate.
    LeastSquares,
    /// The least-squares grey box, unstable, scaled into the stable set (A_v·(1 − 10⁻³)/ρ(A_v)).
    LeastSquaresStabilised,
    /// The static-gain grey box: A_v = 0 and B_v by least squares of v_{k+1} on u_k (always
    /// stable; the right start when the velocity loop settles within one sample).
    StaticGain,
    /// The refined grey box written as a black box (lower simulation error than, or stable
    /// where not, the black box's own least-squares estimate).
    GreyBox,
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
    /// (a local minimum to machine precision, within the stable set when stability is
    /// enforced), rather than on the iteration cap.
    pub converged: bool,
    /// Candidate steps rejected because they left the stable set.
    #[serde(default)]
    pub unstable_steps_rejected: usize,
}

/// The identification report (thesis Tables 5-1 and 5-2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IdentificationReport {
    pub structure: ModelStructure,
    /// The frame of the velocity states (body when the data carry the attitude).
    #[serde(default)]
    pub velocity_frame: VelocityFrame,
    /// Whether stability was enforced ([`IdOptions::enforce_stability`]).
    #[serde(default)]
    pub stability_enforced: bool,
    /// Where the estimate started (least squares, stabilised, or the grey box).
    #[serde(default = "default_start")]
    pub start: ModelStart,
    /// Free parameters (18 grey box / 72 black box with 3 inputs).
    pub parameters: usize,
    /// Standard deviation of each input column over the identification data: the excitation.
    /// An input that hardly varies (a straight run at a constant command) leaves its column of
    /// B and the dynamics it would reveal undetermined, whatever the fit on the same data.
    #[serde(default)]
    pub input_std: Vec<f64>,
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
    /// Stable: ρ(A_v) < 1 for the grey box (positions integrate by design), ρ(A) ≤ 1 + 10⁻⁶
    /// for the black box (integrator modes allowed, nothing growing).
    pub stable: bool,
    /// The refinement step, when run.
    pub refinement: Option<RefinementReport>,
}

fn default_start() -> ModelStart {
    ModelStart::LeastSquares
}

/// How far above 1 the black box's spectral radius may be and still count as stable (its
/// position integrators sit at 1; 1 + 10⁻⁶ grows by 1 % in 10⁴ steps).
pub const MARGINAL_TOLERANCE: f64 = 1e-6;

/// An identified model.
#[derive(Clone, Debug, PartialEq)]
pub struct IdentifiedModel {
    /// A, 6×6.
    pub A: Mat<f64>,
    /// B, 6×n_u.
    pub B: Mat<f64>,
    /// The position output map C (3×6) of the black box; `None` for the grey box (C = [I 0]).
    pub C: Option<Mat<f64>>,
    /// The frame of the velocity states A and B act on; simulate with [`simulate_in_frame`].
    pub velocity_frame: VelocityFrame,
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

/// Free-run simulation of a 6-state model in its velocity frame (module doc, "Velocity
/// frame"), from the world state `x0` = [x y z vx vy vz]; returns the world states, N × 6.
/// With `attitude` = `None` this is [`simulate`]. `attitude` must have one row per input row.
///
/// # Panics
/// If A is not 6×6 or `attitude` has the wrong length (shapes are checked by [`identify`] and
/// by the callers that build models).
pub fn simulate_in_frame(A: &Mat<f64>, B: &Mat<f64>, x0: &[f64], inputs: &Mat<f64>, attitude: Option<&[[f64; 3]]>) -> Mat<f64> {
    match attitude {
        None => simulate(A, B, x0, inputs),
        Some(att) => simulate_body(A, B, x0, inputs, &rotations(att)).1,
    }
}

type Mat3 = crate::preprocess::Mat3;

/// R_k for each attitude row.
fn rotations(att: &[[f64; 3]]) -> Vec<Mat3> {
    att.iter().map(|a| crate::preprocess::rotation_body_to_world(a[0], a[1], a[2])).collect()
}

/// R v.
fn rot(r: &Mat3, v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

/// Rᵀ v.
fn rot_t(r: &Mat3, v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| r[0][i] * v[0] + r[1][i] * v[1] + r[2][i] * v[2])
}

/// World state → ξ = [p, Rᵀ v].
fn to_body(x: &[f64], r: &Mat3) -> [f64; 6] {
    let n = rot_t(r, [x[3], x[4], x[5]]);
    [x[0], x[1], x[2], n[0], n[1], n[2]]
}

/// ξ = [p, ν] → world state [p, R ν].
fn to_world(xi: &[f64; 6], r: &Mat3) -> [f64; 6] {
    let v = rot(r, [xi[3], xi[4], xi[5]]);
    [xi[0], xi[1], xi[2], v[0], v[1], v[2]]
}

/// One step in the body frame: from ξ_k (positions world, velocities body frame), input row k
/// and R_k, the next ξ.
fn step_body(A: &Mat<f64>, B: &Mat<f64>, xi: &[f64; 6], inputs: &Mat<f64>, k: usize, r: &Mat3) -> [f64; 6] {
    let mut z = [0.0; 6];
    for (i, zi) in z.iter_mut().enumerate() {
        let mut v = 0.0;
        for j in 0..6 {
            v += A[(i, j)] * xi[j];
        }
        for j in 0..inputs.ncols() {
            v += B[(i, j)] * inputs[(k, j)];
        }
        *zi = v;
    }
    let d = rot(r, [z[0] - xi[0], z[1] - xi[1], z[2] - xi[2]]);
    [xi[0] + d[0], xi[1] + d[1], xi[2] + d[2], z[3], z[4], z[5]]
}

/// The body-frame free run: (ξ_k, world x_k), both N × 6.
fn simulate_body(A: &Mat<f64>, B: &Mat<f64>, x0: &[f64], inputs: &Mat<f64>, r: &[Mat3]) -> (Mat<f64>, Mat<f64>) {
    let n = inputs.nrows();
    assert!(A.nrows() == 6 && A.ncols() == 6, "simulate_in_frame: A must be 6x6, is {}x{}", A.nrows(), A.ncols());
    assert_eq!(r.len(), n, "simulate_in_frame: one attitude per input row");
    let mut xi = Mat::zeros(n, 6);
    let mut x = Mat::zeros(n, 6);
    if n == 0 {
        return (xi, x);
    }
    let mut cur = to_body(x0, &r[0]);
    for k in 0..n {
        let w = to_world(&cur, &r[k]);
        for j in 0..6 {
            xi[(k, j)] = cur[j];
            x[(k, j)] = w[j];
        }
        if k + 1 < n {
            cur = step_body(A, B, &cur, inputs, k, &r[k]);
        }
    }
    (xi, x)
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
    if let Some(h) = &data.attitude {
        if h.len() != n {
            return Err(SysIdError::Shape {
                field: format!("{field}.attitude"),
                expected: format!("{n} rows (one per state sample)"),
                found: format!("{} rows", h.len()),
            });
        }
        if let Some(k) = h.iter().position(|v| !v.iter().all(|a| a.is_finite())) {
            return Err(SysIdError::Invalid {
                field: format!("{field}.attitude[{k}]"),
                reason: "missing or non-finite; the body-frame model needs the attitude at every sample (trim the data)".into(),
            });
        }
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

#[derive(Clone, Copy)]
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

/// The data in the identification coordinates ξ_k = [p_k, ν_k] (ν = v in the world frame).
fn local_states(data: &IdData) -> Mat<f64> {
    match &data.attitude {
        None => data.states.clone(),
        Some(att) => {
            let r = rotations(att);
            let mut m = data.states.clone();
            for k in 0..m.nrows() {
                let row: Vec<f64> = (0..6).map(|j| data.states[(k, j)]).collect();
                let xi = to_body(&row, &r[k]);
                for j in 3..6 {
                    m[(k, j)] = xi[j];
                }
            }
            m
        }
    }
}

/// Free run from row `start` of `data`: (ξ, world states).
fn free_run(A: &Mat<f64>, B: &Mat<f64>, data: &IdData, start: usize) -> (Mat<f64>, Mat<f64>) {
    let n = data.states.nrows();
    let x0: Vec<f64> = (0..6).map(|j| data.states[(start, j)]).collect();
    let inputs = Mat::from_fn(n - start, data.inputs.ncols(), |k, j| data.inputs[(start + k, j)]);
    match &data.attitude {
        None => {
            let x = simulate(A, B, &x0, &inputs);
            (x.clone(), x)
        }
        Some(att) => simulate_body(A, B, &x0, &inputs, &rotations(&att[start..])),
    }
}

/// What every free run of the simulation-error cost shares, prepared once per identification
/// instead of once per evaluation: the measured states and inputs from row `start` (row-major),
/// the rotations R_k (body frame) and the channel scales. The Levenberg–Marquardt refinement
/// evaluates the cost 2·n_p + 1 times per iteration (the central-difference Jacobian), so
/// [`FreeRunData::residuals`] is the refinement's inner loop; its arithmetic is the one of
/// [`simulate`] / `simulate_body` and of the direct residuals in the tests, operation for
/// operation (the same residuals bit for bit).
struct FreeRunData {
    /// x_k for k ≥ `start`, NaN = missing.
    states: Vec<[f64; 6]>,
    /// u_k for k ≥ `start`, `n_u` per row.
    inputs: Vec<f64>,
    n_u: usize,
    /// R_k for k ≥ `start` when the velocities are in the body frame.
    rotations: Option<Vec<Mat3>>,
    scales: [f64; 6],
}

/// A model's matrices as plain arrays for the free run: A (6×6), B (6 × n_u, row-major), and
/// the black box' C (3×6).
struct RunMatrices {
    a: [[f64; 6]; 6],
    b: Vec<f64>,
    c: Option<[[f64; 6]; 3]>,
}

impl RunMatrices {
    fn new(layout: &Layout, p: &[f64]) -> Self {
        let (A, B, C) = layout.unpack(p);
        RunMatrices {
            a: std::array::from_fn(|i| std::array::from_fn(|j| A[(i, j)])),
            b: (0..6 * layout.n_u).map(|i| B[(i / layout.n_u, i % layout.n_u)]).collect(),
            c: C.map(|C| std::array::from_fn(|i| std::array::from_fn(|j| C[(i, j)]))),
        }
    }

    /// A x + B u (the sums in the order of [`simulate`] and `step_body`).
    fn step(&self, x: &[f64; 6], u: &[f64]) -> [f64; 6] {
        let n_u = u.len();
        std::array::from_fn(|i| {
            let mut v = 0.0;
            for j in 0..6 {
                v += self.a[i][j] * x[j];
            }
            for j in 0..n_u {
                v += self.b[i * n_u + j] * u[j];
            }
            v
        })
    }
}

impl FreeRunData {
    fn new(data: &IdData, start: usize) -> Self {
        let n = data.states.nrows();
        let n_u = data.inputs.ncols();
        FreeRunData {
            states: (start..n).map(|k| std::array::from_fn(|j| data.states[(k, j)])).collect(),
            inputs: (start..n).flat_map(|k| (0..n_u).map(move |j| data.inputs[(k, j)])).collect(),
            n_u,
            rotations: data.attitude.as_ref().map(|att| rotations(&att[start..])),
            scales: channel_scales(&data.states),
        }
    }

    fn input(&self, k: usize) -> &[f64] {
        &self.inputs[k * self.n_u..(k + 1) * self.n_u]
    }

    /// Scaled free-run simulation residuals of the parameters `p` (states, and for the black
    /// box the position outputs C ξ_k), in time order.
    fn residuals(&self, layout: &Layout, p: &[f64]) -> Vec<f64> {
        let mats = RunMatrices::new(layout, p);
        let n = self.states.len();
        let mut r = Vec::with_capacity(n * 9);
        let mut cur = match &self.rotations {
            None => self.states[0],
            Some(r_all) => to_body(&self.states[0], &r_all[0]),
        };
        for k in 0..n {
            let world = match &self.rotations {
                None => cur,
                Some(r_all) => to_world(&cur, &r_all[k]),
            };
            self.push_residuals(&mut r, k, &cur, &world, mats.c.as_ref());
            if k + 1 < n {
                cur = self.next_state(&mats, &cur, k);
            }
        }
        r
    }

    /// The free run's next state: x̂_{k+1} = A x̂_k + B u_k, or in the body frame `step_body`'s
    /// ξ_{k+1} (positions advanced by R_k times the model's position increment).
    fn next_state(&self, mats: &RunMatrices, cur: &[f64; 6], k: usize) -> [f64; 6] {
        let z = mats.step(cur, self.input(k));
        match &self.rotations {
            None => z,
            Some(r_all) => {
                let d = rot(&r_all[k], [z[0] - cur[0], z[1] - cur[1], z[2] - cur[2]]);
                [cur[0] + d[0], cur[1] + d[1], cur[2] + d[2], z[3], z[4], z[5]]
            }
        }
    }

    /// Row k's residuals: the measured states against the world state, then (black box) the
    /// measured positions against C ξ_k.
    fn push_residuals(&self, r: &mut Vec<f64>, k: usize, xi: &[f64; 6], world: &[f64; 6], c: Option<&[[f64; 6]; 3]>) {
        let m = &self.states[k];
        for j in 0..6 {
            if m[j].is_finite() {
                r.push((m[j] - world[j]) / self.scales[j]);
            }
        }
        if let Some(c) = c {
            for i in 0..3 {
                if m[i].is_finite() {
                    let y: f64 = (0..6).map(|j| c[i][j] * xi[j]).sum();
                    r.push((m[i] - y) / self.scales[i]);
                }
            }
        }
    }
}

fn sum_sq(r: &[f64]) -> f64 {
    let s: f64 = r.iter().map(|v| v * v).sum();
    if s.is_finite() { s } else { f64::INFINITY }
}

/// ρ of the block that must be stable: A_v for the grey box, A for the black box.
fn stability_radius(structure: ModelStructure, A: &Mat<f64>) -> f64 {
    match structure {
        ModelStructure::GreyBox => spectral_radius(&Mat::from_fn(3, 3, |i, j| A[(3 + i, 3 + j)])),
        ModelStructure::BlackBox => spectral_radius(A),
    }
}

/// Inside the stable set (module doc, "Stability").
fn is_stable(structure: ModelStructure, A: &Mat<f64>) -> bool {
    let r = stability_radius(structure, A);
    match structure {
        ModelStructure::GreyBox => r < 1.0,
        ModelStructure::BlackBox => r <= 1.0 + MARGINAL_TOLERANCE,
    }
}

/// Column `i` of the central-difference Jacobian of the residuals at `p` (step relative to
/// |p_i| or to the regressor's RMS `reg_i`).
fn jacobian_column(layout: &Layout, run: &FreeRunData, p: &[f64], i: usize, reg_i: f64) -> Vec<f64> {
    let h = 1e-6 * p[i].abs().max(1.0 / reg_i);
    let mut pp = p.to_vec();
    pp[i] += h;
    let rp = run.residuals(layout, &pp);
    pp[i] -= 2.0 * h;
    let rm = run.residuals(layout, &pp);
    rp.iter().zip(&rm).map(|(a, b)| (a - b) / (2.0 * h)).collect()
}

/// Levenberg–Marquardt on the simulation error with a central-difference Jacobian; with
/// `options.enforce_stability`, candidate steps outside the stable set are rejected.
fn refine(layout: &Layout, p0: Vec<f64>, data: &IdData, run: &FreeRunData, options: &IdOptions) -> (Vec<f64>, RefinementReport) {
    use faer::linalg::solvers::Solve;
    let reg = layout.regressor_rms(data);
    let n_p = p0.len();
    let mut p = p0;
    let mut r = run.residuals(layout, &p);
    let mut cost = sum_sq(&r);
    let cost_initial = cost;
    let mut lambda = 1e-3;
    let mut iterations = 0;
    let mut converged = false;
    let mut rejected = 0;
    if !cost.is_finite() {
        return (p, RefinementReport { iterations: 0, cost_initial, cost_final: cost, converged: false, unstable_steps_rejected: 0 });
    }
    'outer: while iterations < options.max_iterations {
        iterations += 1;
        // Jacobian of the residuals, m × n_p.
        let m = r.len();
        let columns: Vec<Vec<f64>> = (0..n_p).map(|i| jacobian_column(layout, run, &p, i, reg[i])).collect();
        let jac = Mat::<f64>::from_fn(m, n_p, |a, i| columns[i][a]);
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
            let admissible = !options.enforce_stability || is_stable(layout.structure, &layout.unpack(&cand).0);
            if !admissible {
                rejected += 1;
            }
            let (rc, cc) = if admissible {
                let rc = run.residuals(layout, &cand);
                let cc = sum_sq(&rc);
                (rc, cc)
            } else {
                (Vec::new(), f64::INFINITY)
            };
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
                // No (stable) step lowers the cost: a local minimum to machine precision.
                converged = true;
                break 'outer;
            }
        }
    }
    (p, RefinementReport { iterations, cost_initial, cost_final: cost, converged, unstable_steps_rejected: rejected })
}

/// The one-step least-squares estimate of the parameters in the identification coordinates
/// `xi` (see the module doc, step 1).
fn least_squares_start(layout: &Layout, data: &IdData, xi: &Mat<f64>, rows: &[usize]) -> Vec<f64> {
    let n_u = layout.n_u;
    let n = xi.nrows();
    let mut p = vec![0.0; layout.n_params()];
    match layout.structure {
        ModelStructure::GreyBox => {
            let phi = Mat::from_fn(rows.len(), 3 + n_u, |r, c| {
                let k = rows[r];
                if c < 3 { xi[(k, 3 + c)] } else { data.inputs[(k, c - 3)] }
            });
            let y = Mat::from_fn(rows.len(), 3, |r, c| xi[(rows[r] + 1, 3 + c)]);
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
                if c < 6 { xi[(k, c)] } else { data.inputs[(k, c - 6)] }
            });
            // Targets: ν_{k+1}, and for the positions p_k + R_kᵀ (p_{k+1} − p_k).
            let rot_k: Option<Vec<Mat3>> = data.attitude.as_ref().map(|a| rotations(a));
            let y = Mat::from_fn(rows.len(), 6, |r, c| {
                let k = rows[r];
                match (&rot_k, c) {
                    (Some(rk), 0..=2) => {
                        let d = rot_t(&rk[k], [xi[(k + 1, 0)] - xi[(k, 0)], xi[(k + 1, 1)] - xi[(k, 1)], xi[(k + 1, 2)] - xi[(k, 2)]]);
                        xi[(k, c)] + d[c]
                    }
                    _ => xi[(k + 1, c)],
                }
            });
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
            let full: Vec<usize> = (0..n).filter(|&k| row_finite(xi, k)).collect();
            let phx = Mat::from_fn(full.len(), 6, |r, c| xi[(full[r], c)]);
            let yx = Mat::from_fn(full.len(), 3, |r, c| xi[(full[r], c)]);
            let tc = least_squares(&phx, &yx);
            let o = 36 + 6 * n_u;
            for i in 0..3 {
                for j in 0..6 {
                    p[o + i * 6 + j] = tc[(j, i)];
                }
            }
        }
    }
    p
}

/// The static-gain grey box: A_v = 0, B_v from least squares of ν_{k+1} on u_k.
fn static_gain_start(layout: &Layout, data: &IdData, xi: &Mat<f64>, rows: &[usize]) -> Vec<f64> {
    let n_u = layout.n_u;
    let phi = Mat::from_fn(rows.len(), n_u, |r, c| data.inputs[(rows[r], c)]);
    let y = Mat::from_fn(rows.len(), 3, |r, c| xi[(rows[r] + 1, 3 + c)]);
    let th = least_squares(&phi, &y);
    let mut p = vec![0.0; layout.n_params()];
    for i in 0..3 {
        for j in 0..n_u {
            p[9 + i * n_u + j] = th[(j, i)];
        }
    }
    p
}

/// The grey-box parameters written as black-box parameters (C = [I 0]).
fn grey_as_black(grey: &[f64], n_u: usize, dt: f64) -> Vec<f64> {
    let mut p = vec![0.0; ModelStructure::BlackBox.parameter_count(n_u)];
    for i in 0..3 {
        p[i * 6 + i] = 1.0;
        p[i * 6 + 3 + i] = dt;
        for j in 0..3 {
            p[(3 + i) * 6 + 3 + j] = grey[i * 3 + j];
        }
        for j in 0..n_u {
            p[36 + (3 + i) * n_u + j] = grey[9 + i * n_u + j];
        }
        p[36 + 6 * n_u + i * 6 + i] = 1.0;
    }
    p
}

/// The estimate: least squares, the stable start, the refinement (steps 1–2 of the module doc).
fn estimate(
    layout: &Layout,
    data: &IdData,
    xi: &Mat<f64>,
    rows: &[usize],
    start: usize,
    options: &IdOptions,
) -> (Vec<f64>, ModelStart, Option<RefinementReport>) {
    let mut p = least_squares_start(layout, data, xi, rows);
    let mut origin = ModelStart::LeastSquares;
    let run = FreeRunData::new(data, start);
    if options.enforce_stability {
        let cost = |q: &[f64]| sum_sq(&run.residuals(layout, q));
        match layout.structure {
            ModelStructure::GreyBox => {
                let rho = stability_radius(ModelStructure::GreyBox, &layout.unpack(&p).0);
                if !(rho < 1.0) {
                    let f = if rho.is_finite() && rho > 0.0 { (1.0 - 1e-3) / rho } else { 0.0 };
                    for v in p.iter_mut().take(9) {
                        *v *= f;
                    }
                    origin = ModelStart::LeastSquaresStabilised;
                }
                // The static-gain start, when its free run is closer to the data.
                let st = static_gain_start(layout, data, xi, rows);
                if cost(&st) < cost(&p) {
                    p = st;
                    origin = ModelStart::StaticGain;
                }
            }
            ModelStructure::BlackBox => {
                let grey_layout = Layout { structure: ModelStructure::GreyBox, ..*layout };
                let (g, _, _) = estimate(&grey_layout, data, xi, rows, start, options);
                let from_grey = grey_as_black(&g, layout.n_u, layout.dt);
                let ls_ok = is_stable(ModelStructure::BlackBox, &layout.unpack(&p).0);
                if !ls_ok || cost(&from_grey) <= cost(&p) {
                    p = from_grey;
                    origin = ModelStart::GreyBox;
                }
            }
        }
    }
    if options.refine {
        let (pr, rep) = refine(layout, p, data, &run, options);
        (pr, origin, Some(rep))
    } else {
        (p, origin, None)
    }
}

/// Identify a model from `data` (prediction-error least squares, then, if `options.refine`,
/// the simulation-error refinement), scoring it on `validation` too when given. The velocity
/// frame is the body frame when `data.attitude` is given (then `validation.attitude` must be
/// given too), else the world frame.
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
        if v.attitude.is_some() != data.attitude.is_some() {
            return Err(SysIdError::Invalid {
                field: "validation.attitude".into(),
                reason: format!(
                    "must be given exactly when the identification data's attitude is ({} there): both data sets need the same velocity frame",
                    if data.attitude.is_some() { "given" } else { "absent" }
                ),
            });
        }
    }
    if options.max_iterations > 10_000 {
        return Err(SysIdError::Invalid { field: "max_iterations".into(), reason: "at most 10000".into() });
    }
    let n_u = data.inputs.ncols();
    let layout = Layout { structure: options.structure, n_u, dt: data.dt };
    let frame = if data.attitude.is_some() { VelocityFrame::Body } else { VelocityFrame::World };
    let rot_all: Option<Vec<Mat3>> = data.attitude.as_ref().map(|a| rotations(a));
    let n = data.states.nrows();
    let xi = local_states(data);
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
    let start = first_complete(&data.states).ok_or_else(|| SysIdError::TooFewSamples { field: "data.states".into(), needed: 1, found: 0 })?;
    let (p, origin, refinement) = estimate(&layout, data, &xi, &rows, start, options);
    let (A, B, C) = layout.unpack(&p);
    let score = |d: &IdData| -> Option<FitReport> {
        let s = first_complete(&d.states)?;
        let (_, sim) = free_run(&A, &B, d, s);
        let meas = Mat::from_fn(d.states.nrows() - s, 6, |k, j| d.states[(s + k, j)]);
        Some(fit_report(&meas, &sim, &STATE_NAMES))
    };
    let identification = score(data).expect("a complete row exists");
    let validation_fit = match validation {
        Some(v) => Some(score(v).ok_or_else(|| SysIdError::TooFewSamples { field: "validation.states".into(), needed: 1, found: 0 })?),
        None => None,
    };
    // One-step prediction on the identification data (world states).
    let mut pred = Mat::from_fn(n, 6, |_, _| f64::NAN);
    for k in 0..n.saturating_sub(1) {
        if row_finite(&data.states, k) {
            let next: [f64; 6] = match &rot_all {
                None => {
                    let mut x = [0.0; 6];
                    for (i, xi_) in x.iter_mut().enumerate() {
                        let mut s = 0.0;
                        for j in 0..6 {
                            s += A[(i, j)] * data.states[(k, j)];
                        }
                        for j in 0..n_u {
                            s += B[(i, j)] * data.inputs[(k, j)];
                        }
                        *xi_ = s;
                    }
                    x
                }
                Some(r) => {
                    let cur: [f64; 6] = std::array::from_fn(|j| xi[(k, j)]);
                    to_world(&step_body(&A, &B, &cur, &data.inputs, k, &r[k]), &r[k + 1])
                }
            };
            for i in 0..6 {
                pred[(k + 1, i)] = next[i];
            }
        }
    }
    let one_step = fit_report(&data.states, &pred, &STATE_NAMES);
    let rho = spectral_radius(&A);
    let stable = is_stable(options.structure, &A);
    let rho_v = match options.structure {
        ModelStructure::GreyBox => Some(stability_radius(ModelStructure::GreyBox, &A)),
        ModelStructure::BlackBox => None,
    };
    Ok(IdentifiedModel {
        A,
        B,
        C,
        velocity_frame: frame,
        report: IdentificationReport {
            structure: options.structure,
            velocity_frame: frame,
            stability_enforced: options.enforce_stability,
            start: origin,
            parameters: layout.n_params(),
            input_std: (0..n_u)
                .map(|j| {
                    let m = (0..n).map(|k| data.inputs[(k, j)]).sum::<f64>() / n as f64;
                    ((0..n).map(|k| (data.inputs[(k, j)] - m).powi(2)).sum::<f64>() / (n.max(2) - 1) as f64).sqrt()
                })
                .collect(),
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The direct path the refinement used before [`FreeRunData`]: `free_run` (inputs copied,
    /// rotations rebuilt, both state matrices filled) and the residuals read off them.
    fn direct_residuals(layout: &Layout, p: &[f64], data: &IdData, start: usize) -> Vec<f64> {
        let scales = channel_scales(&data.states);
        let (A, B, C) = layout.unpack(p);
        let n = data.states.nrows();
        let (xi, sim) = free_run(&A, &B, data, start);
        let mut r = Vec::new();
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
                        let y: f64 = (0..6).map(|j| C[(i, j)] * xi[(k, j)]).sum();
                        r.push((m - y) / scales[i]);
                    }
                }
            }
        }
        r
    }

    /// A wavy run with missing samples (the first two rows among them) and an attitude that turns.
    fn wavy_data(n: usize, with_attitude: bool) -> IdData {
        let wave = |k: usize, j: usize| ((k as f64) * (0.07 + 0.013 * j as f64) + j as f64).sin() * (1.0 + j as f64);
        IdData {
            states: Mat::from_fn(n, 6, |k, j| if k < 2 || (k * 7 + j) % 23 == 0 { f64::NAN } else { wave(k, j) + 0.1 * k as f64 }),
            inputs: Mat::from_fn(n, 3, |k, j| wave(k, j + 6)),
            dt: 0.5,
            attitude: with_attitude.then(|| (0..n).map(|k| [0.05 * wave(k, 9), 0.03 * wave(k, 10), 0.01 * k as f64]).collect()),
        }
    }

    #[test]
    fn the_prepared_free_run_gives_the_direct_residuals_bit_for_bit() {
        for structure in [ModelStructure::GreyBox, ModelStructure::BlackBox] {
            for with_attitude in [false, true] {
                let data = wavy_data(300, with_attitude);
                let layout = Layout { structure, n_u: 3, dt: data.dt };
                let p: Vec<f64> = (0..layout.n_params()).map(|i| 0.15 * ((i as f64) * 1.7).cos()).collect();
                let start = first_complete(&data.states).unwrap();
                assert_eq!(start, 2);
                let fast = FreeRunData::new(&data, start).residuals(&layout, &p);
                let direct = direct_residuals(&layout, &p, &data, start);
                assert!(fast.len() > 1000 && fast.iter().all(|v| v.is_finite()), "{structure:?}: {} residuals", fast.len());
                let fast_bits: Vec<u64> = fast.iter().map(|v| v.to_bits()).collect();
                let direct_bits: Vec<u64> = direct.iter().map(|v| v.to_bits()).collect();
                assert_eq!(fast_bits, direct_bits, "{structure:?}, attitude {with_attitude}");
            }
        }
    }
}
