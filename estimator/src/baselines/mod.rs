//! The thesis' baselines.
//!
//! - [`filter`]: 4th-order Butterworth low-pass with zero-phase (forward-backward) filtering,
//!   NaN-gap aware;
//! - [`sonar_slam`]: the "sonar-based SLAM" baseline after Roman & Singh (2007), reduced to one
//!   submap as the thesis used it (method note §7): dead reckoning, a linear Kalman filter on
//!   position and velocity, and a k-nearest-neighbour range lookup in a map from an earlier run;
//! - [`smoothing_spline`]: the cubic smoothing spline of each row, its smoothing chosen by
//!   maximum likelihood (no truth), and its oracle (smoothing chosen against the truth).

pub mod filter;
pub mod smoothing_spline;
pub mod sonar_slam;

use thiserror::Error;

/// Invalid settings or input data of a baseline. Every variant names the field at fault.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum BaselineError {
    /// A setting is out of range.
    #[error("setting `{field}`: {reason}")]
    Setting { field: String, reason: String },
    /// Input data are malformed (shape, length, non-finite value, ordering).
    #[error("input `{field}`{}: {reason}", index.map(|i| format!(" at sample {i}")).unwrap_or_default())]
    Input { field: String, index: Option<usize>, reason: String },
    /// A numerical failure (a covariance lost positive definiteness).
    #[error("numerical failure in `{field}`: {reason}")]
    Numerical { field: String, reason: String },
}

impl BaselineError {
    pub(crate) fn setting(field: &str, reason: impl Into<String>) -> Self {
        BaselineError::Setting { field: field.into(), reason: reason.into() }
    }
    pub(crate) fn input(field: &str, index: Option<usize>, reason: impl Into<String>) -> Self {
        BaselineError::Input { field: field.into(), index, reason: reason.into() }
    }
    /// The field the error is about.
    pub fn field(&self) -> &str {
        match self {
            BaselineError::Setting { field, .. }
            | BaselineError::Input { field, .. }
            | BaselineError::Numerical { field, .. } => field,
        }
    }
}
