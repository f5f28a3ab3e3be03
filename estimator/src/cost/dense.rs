//! Dense O(n_T³) reference evaluation of J and ∇J (test oracle and fallback for problems
//! without recognised structure). OWNER: GD helper.

use crate::problem::Problem;
use crate::result::CostTerms;

/// J, its terms and ∇J at z = [θ; b], forming Σ_y(θ) densely. `None` when Σ_y is not PD.
pub fn cost_grad(problem: &Problem, z: &[f64]) -> Option<(CostTerms, Vec<f64>)> {
    let _ = (problem, z);
    todo!("GD helper")
}
