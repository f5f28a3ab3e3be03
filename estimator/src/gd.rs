//! GD stage: quasi-Newton (L-BFGS, strong Wolfe) and Newton / trust region on the
//! block-tridiagonal Hessian. OWNER: GD helper.

use crate::control::Control;
use crate::error::EstimatorError;
use crate::problem::Problem;
use crate::result::{Evaluator, StopReason};
use crate::settings::GdSettings;

/// What the GD stage returns.
#[derive(Clone, Debug, PartialEq)]
pub struct GdOutcome {
    /// Final z = [θ; b].
    pub z: Vec<f64>,
    pub cost: f64,
    pub cost_start: f64,
    pub iterations: usize,
    pub stop_reason: StopReason,
    pub gradient_norm: f64,
    pub evaluator: Evaluator,
    /// "lbfgs" or "newton".
    pub method: &'static str,
}

/// Minimise J from `z0`. Reports `Stage::Gd` progress once per iteration, returns
/// `Err(Cancelled)` when cancelled, and stops with `StopReason::TimeLimit` at the deadline.
/// Never returns a point with a higher J than `z0`.
pub fn minimize(problem: &Problem, z0: Vec<f64>, settings: &GdSettings, ctl: &Control) -> Result<GdOutcome, EstimatorError> {
    let _ = (problem, z0, settings, ctl);
    todo!("GD helper")
}
