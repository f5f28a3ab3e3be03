//! The dual Kalman (RTS) smoother for θ with the output covariance held fixed. OWNER: baselines helper.

use crate::control::Control;
use crate::error::EstimatorError;
use crate::problem::Problem;

/// Closed-form smoothed θ (and b, when estimated) as z = [θ; b].
pub fn dual_kalman_smoother(problem: &Problem, ctl: &Control) -> Result<Vec<f64>, EstimatorError> {
    let _ = (problem, ctl);
    todo!("baselines helper")
}
