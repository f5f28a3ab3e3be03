//! What a solve returns.

use faer::Mat;
use serde::{Deserialize, Serialize};

/// Which implementation evaluated J and its gradient.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Evaluator {
    /// Block-diagonal Σ_y: per-step sums, O(n_T).
    Independent,
    /// Kalman prediction-error decomposition and its adjoint, O(n_T).
    Propagated,
    /// Dense Σ_y, O(n_T³) (reference-form problems without recognised structure).
    Dense,
}

/// Why the GD stage stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// ‖∇J‖ below tolerance.
    GradientTolerance,
    /// Relative decrease of J below tolerance.
    CostTolerance,
    /// The line search / trust region could not make progress (at machine precision).
    NoProgress,
    /// Iteration cap reached.
    MaxIterations,
    /// The solve's wall-time limit was reached; the best point so far is returned.
    TimeLimit,
    /// GD was not run (a method without it).
    NotRun,
}

/// Clarabel's outcome, as reported (outcomes are statuses, not errors).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SdpReport {
    /// Clarabel's `SolverStatus` as text (`Solved`, `AlmostSolved`, `MaxIterations`, `MaxTime`, …);
    /// for a batched SDP the worst batch status.
    pub status: String,
    /// Objective tr(M S Mᵀ − I) + γ + β (sum over batches when batched).
    pub objective: f64,
    /// Interior-point iterations (sum over batches).
    pub iterations: u32,
    /// Batch size used (`None`: full horizon).
    pub batch_size: Option<usize>,
    /// Number of SDPs solved.
    pub batches: usize,
    /// Wall time of the SDP stage in seconds.
    pub solve_time_s: f64,
}

/// Wall time per stage, seconds.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    pub warm_start_s: f64,
    pub gd_s: f64,
    pub posterior_s: f64,
    pub total_s: f64,
}

/// The cost J split in its three terms.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CostTerms {
    /// log det Σ_y(θ)
    pub logdet: f64,
    /// ‖y − C(θ) x̄ − b‖²_{Σ_y⁻¹}
    pub residual: f64,
    /// ‖θ − μ_θ‖²_{Σ_θ⁻¹}
    pub prior: f64,
}

impl CostTerms {
    pub fn total(&self) -> f64 {
        self.logdet + self.residual + self.prior
    }
}

/// The estimate for one problem (one output row, or all rows jointly).
#[derive(Clone, Debug, PartialEq)]
pub struct Estimate {
    /// The rows of the original problem this estimate covers.
    pub rows: Vec<usize>,
    /// θ̂, n_T × n_θ (row k = vec(C_k) row-major).
    pub theta: Mat<f64>,
    /// b̂ (zeros when not estimated), n_y.
    pub bias: Vec<f64>,
    /// Nominal reconstruction C_k(θ̂) x̄_k + b̂ (the thesis' ŷ), n_T × n_y.
    pub predicted: Mat<f64>,
    /// Smoothed reconstruction C_k(θ̂) E[x_k | y] + b̂, n_T × n_y.
    pub smoothed: Mat<f64>,
    /// Posterior standard deviation of `predicted` (Laplace), when computed.
    pub predicted_std: Option<Mat<f64>>,
    /// Posterior standard deviation of `smoothed` (θ uncertainty plus the smoothed state's), when computed.
    pub smoothed_std: Option<Mat<f64>>,
    /// Posterior standard deviation of θ (diagonal of the Laplace covariance), n_T × n_θ.
    pub theta_std: Option<Mat<f64>>,
    /// Why the posterior is missing, when it is.
    pub posterior_note: Option<String>,
    /// J at the warm start and at the end.
    pub cost_warm_start: f64,
    pub cost: f64,
    pub cost_terms: CostTerms,
    pub warm_start: String,
    pub sdp: Option<SdpReport>,
    pub evaluator: Evaluator,
    pub iterations: usize,
    pub stop_reason: StopReason,
    pub gradient_norm: f64,
    pub timings: Timings,
    /// Factors applied to Σ_x and Σ_v when the noise scales were chosen automatically.
    pub noise_scale: Option<NoiseScale>,
    /// Every warm start GD ran from (one, or the candidates of a multi-start, in the order
    /// tried); `warm_start` names the one kept.
    pub starts: Vec<StartOutcome>,
}

/// GD from one warm start.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StartOutcome {
    pub warm_start: String,
    /// J at the warm start and after GD from it.
    pub cost_warm_start: f64,
    pub cost: f64,
    pub iterations: usize,
    pub warm_start_s: f64,
    pub gd_s: f64,
}

/// The automatically chosen noise scales.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct NoiseScale {
    pub state_factor: f64,
    pub measurement_factor: f64,
    /// The approximate log evidence at the chosen factors.
    pub log_evidence: f64,
}

/// The result of a solve over all rows: per-row estimates and their stacking.
#[derive(Clone, Debug, PartialEq)]
pub struct Solution {
    pub parts: Vec<Estimate>,
    /// Stacked θ̂ (n_T × n_θ of the full problem).
    pub theta: Mat<f64>,
    pub bias: Vec<f64>,
    pub predicted: Mat<f64>,
    pub smoothed: Mat<f64>,
    pub predicted_std: Option<Mat<f64>>,
    pub smoothed_std: Option<Mat<f64>>,
    /// Sum of the parts' J.
    pub cost: f64,
    pub cost_warm_start: f64,
    pub timings: Timings,
}

impl Solution {
    /// C_k as an n_y × n_x matrix.
    pub fn output_map(&self, k: usize, n_y: usize, n_x: usize) -> Mat<f64> {
        Mat::from_fn(n_y, n_x, |i, j| self.theta[(k, i * n_x + j)])
    }
}
