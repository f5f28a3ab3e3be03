//! Automatic choice of the noise scales (method note §8). OWNER: GD helper.

use crate::control::Control;
use crate::error::EstimatorError;
use crate::problem::Problem;
use crate::result::NoiseScale;
use crate::settings::SolveSettings;

/// Choose factors for Σ_x and Σ_v maximising the Laplace evidence; returns the rescaled problem.
pub fn choose(problem: &Problem, settings: &SolveSettings, ctl: &Control) -> Result<(Problem, NoiseScale), EstimatorError> {
    let _ = (problem, settings, ctl);
    todo!("GD helper")
}
