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
    /// Whether it stopped on the tolerance (rather than the iteration cap or no progress).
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

/// Identify a model from `data`, scoring it on `validation` too when given.
pub fn identify(data: &IdData, validation: Option<&IdData>, options: &IdOptions) -> Result<IdentifiedModel, SysIdError> {
    let _ = (data, validation, options);
    Err(SysIdError::Invalid { field: "structure".into(), reason: "identification is being implemented".into() })
}
