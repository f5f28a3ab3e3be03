//! Typed errors. Every variant names the field (and step) at fault and says what to fix.

use thiserror::Error;

/// A problem that fails validation. Field names are the structured problem format's
/// (`docs/problem-format.md`), e.g. `measurement_noise`, `state_covariance.blocks`.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ProblemError {
    /// The horizon has no steps.
    #[error("horizon must have at least one step (n_T >= 1), found 0 rows in `{field}`")]
    EmptyHorizon { field: String },
    /// A matrix has the wrong shape.
    #[error("`{field}`{} must be {}x{}, found {}x{}", step_text(*step), expected.0, expected.1, found.0, found.1)]
    Shape { field: String, step: Option<usize>, expected: (usize, usize), found: (usize, usize) },
    /// A list has the wrong length.
    #[error("`{field}` must have {expected} entries, found {found}")]
    Length { field: String, expected: usize, found: usize },
    /// A value that must be finite is NaN or infinite (only measurements may be NaN, meaning missing).
    #[error("`{field}`{} has a non-finite value at [{}, {}]", step_text(*step), index.0, index.1)]
    NonFinite { field: String, step: Option<usize>, index: (usize, usize) },
    /// A covariance is not symmetric.
    #[error("`{field}`{} must be symmetric: entries [{}, {}] and [{}, {}] differ by {asymmetry:e}", step_text(*step), index.0, index.1, index.1, index.0)]
    NotSymmetric { field: String, step: Option<usize>, index: (usize, usize), asymmetry: f64 },
    /// A covariance is not positive definite.
    #[error("`{field}`{} must be positive definite: its smallest eigenvalue is {min_eigenvalue:e}", step_text(*step))]
    NotPositiveDefinite { field: String, step: Option<usize>, min_eigenvalue: f64 },
    /// Any other invalid value.
    #[error("`{field}`: {reason}")]
    Invalid { field: String, reason: String },
}

fn step_text(step: Option<usize>) -> String {
    match step {
        Some(k) => format!(" at step {k}"),
        None => String::new(),
    }
}

impl ProblemError {
    pub(crate) fn shape(field: &str, step: Option<usize>, expected: (usize, usize), found: (usize, usize)) -> Self {
        ProblemError::Shape { field: field.into(), step, expected, found }
    }
    /// The field the error is about.
    pub fn field(&self) -> &str {
        match self {
            ProblemError::EmptyHorizon { field }
            | ProblemError::Shape { field, .. }
            | ProblemError::Length { field, .. }
            | ProblemError::NonFinite { field, .. }
            | ProblemError::NotSymmetric { field, .. }
            | ProblemError::NotPositiveDefinite { field, .. }
            | ProblemError::Invalid { field, .. } => field,
        }
    }
}

/// An invalid solver setting.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("setting `{field}`: {reason}")]
pub struct SettingsError {
    pub field: String,
    pub reason: String,
}

impl SettingsError {
    pub(crate) fn new(field: &str, reason: impl Into<String>) -> Self {
        SettingsError { field: field.into(), reason: reason.into() }
    }
}

/// Why a solve could not produce a result. Solver outcomes that still give an estimate
/// (iteration limits, time limits, an inaccurate SDP) are not errors: they are reported in the
/// result's statuses and stop reasons.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum EstimatorError {
    #[error("invalid problem: {0}")]
    Problem(#[from] ProblemError),
    #[error("invalid settings: {0}")]
    Settings(#[from] SettingsError),
    /// The SDP would need more memory than the budget allows.
    #[error(
        "the SDP over {steps} steps would need about {estimated_bytes} bytes, over the budget of {budget_bytes} bytes; \
         use the batched SDP with batch size {suggested_batch_size} or less, or raise the memory budget"
    )]
    SdpTooLarge { steps: usize, estimated_bytes: u64, budget_bytes: u64, suggested_batch_size: usize },
    /// The SDP solver could not set up or factor the problem at all (no iterate to use).
    #[error("SDP solver failed: {0}")]
    SdpSetup(String),
    /// The solve was cancelled through its cancellation token.
    #[error("cancelled")]
    Cancelled,
    /// A numerical failure that leaves no usable estimate (for example Σ_y(θ) not positive
    /// definite at the warm start).
    #[error("numerical failure in {stage}: {reason}")]
    Numerical { stage: String, reason: String },
}
