//! The exact MAP cost J(θ, b) and its analytic gradient.
//!
//! OWNER: GD helper. Contract used by other modules (keep these signatures):
//! - [`CostModel::new`], [`CostModel::evaluator`], [`CostModel::cost`], [`CostModel::cost_grad`],
//!   [`CostModel::terms`];
//! - [`dense::cost_grad`] the O(n_T³) reference.

use crate::error::EstimatorError;
use crate::problem::Problem;
use crate::result::{CostTerms, Evaluator};

pub mod dense;

/// J and ∇J for one problem, using the fastest structured evaluator the problem allows.
pub struct CostModel<'a> {
    problem: &'a Problem,
}

impl<'a> CostModel<'a> {
    /// Prepare the evaluator (factorisations of the constant covariances happen here).
    pub fn new(problem: &'a Problem) -> Result<Self, EstimatorError> {
        let _ = problem;
        todo!("GD helper")
    }
    pub fn problem(&self) -> &Problem {
        self.problem
    }
    pub fn evaluator(&self) -> Evaluator {
        todo!("GD helper")
    }
    /// J(z), z = [θ; b]. `None` when Σ_y(θ) is not positive definite (J = +∞).
    pub fn cost(&self, z: &[f64]) -> Option<f64> {
        let _ = z;
        todo!("GD helper")
    }
    /// J(z) and ∇J(z) written into `grad` (len n_decision). `None` as for [`CostModel::cost`].
    pub fn cost_grad(&self, z: &[f64], grad: &mut [f64]) -> Option<f64> {
        let _ = (z, grad);
        todo!("GD helper")
    }
    /// The three terms of J.
    pub fn terms(&self, z: &[f64]) -> Option<CostTerms> {
        let _ = z;
        todo!("GD helper")
    }
}
