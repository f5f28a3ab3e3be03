//! Laplace posterior at the optimum and the smoothed reconstruction. OWNER: GD helper.

use faer::Mat;

use crate::problem::Problem;

/// Smoothed state E[x_k | y, θ] (n_T × n_x) and the diagonal-block covariances Cov[x_k | y, θ].
pub fn smoothed_states(problem: &Problem, z: &[f64]) -> Option<(Mat<f64>, Vec<Mat<f64>>)> {
    let _ = (problem, z);
    todo!("GD helper")
}

/// Error bars from the Laplace approximation (Hessian of J at the optimum).
#[derive(Clone, Debug, PartialEq)]
pub struct Posterior {
    /// Standard deviation of each θ entry, n_T × n_θ.
    pub theta_std: Mat<f64>,
    /// Standard deviation of C_k x̄_k + b, n_T × n_y.
    pub predicted_std: Mat<f64>,
    /// Standard deviation of C_k E[x_k|y] + b (θ and state uncertainty), n_T × n_y.
    pub smoothed_std: Mat<f64>,
}

/// The Laplace posterior at `z`; `Err(reason)` when it cannot be formed (Hessian not PD,
/// problem too large for the dense path).
pub fn laplace(problem: &Problem, z: &[f64]) -> Result<Posterior, String> {
    let _ = (problem, z);
    todo!("GD helper")
}
