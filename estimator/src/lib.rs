//! # sdpgd-estimator: SDP-GD estimation of time-varying output maps
//!
//! Estimates the output maps C_k of a linear model
//!
//! ```text
//! x_{k+1} = A_k x_k + B_k u_k + w_k,   y_k = C_k x_k + b + v_k,   θ_k = vec(C_k)
//! ```
//!
//! by maximum a posteriori estimation (Vakili et al., IEEE L-CSS 2023):
//!
//! ```text
//! θ̂ = argmin J(θ),  J(θ) = log det Σ_y(θ) + ‖y − C(θ) x̄ − b‖²_{Σ_y(θ)⁻¹} + ‖θ − μ_θ‖²_{Σ_θ⁻¹},
//! Σ_y(θ) = C(θ) Σ_x C(θ)ᵀ + Σ_v,
//! ```
//!
//! warm-started by a semidefinite surrogate (solved with Clarabel's PSD cones, over the whole
//! horizon or in batches) and refined on the exact cost by a quasi-Newton or Newton method whose
//! cost and gradient take O(n_T) time. The method is stated in full in `docs/method.md`; the
//! names used here against the paper's symbols and the MATLAB reference's in `docs/glossary.md`.
//!
//! Pure library: no async, no network, no files.
//!
//! ## Layout
//!
//! - [`problem`]: the model ([`Problem`]), covariance models, prior; [`validate`] its checks.
//! - [`format`]: the JSON problem format (structured and reference forms).
//! - [`cost`]: J and ∇J (independent, propagated and dense evaluators).
//! - [`sdp`]: the SDP warm start; [`smoother`]: the dual Kalman smoother warm start.
//! - [`gd`]: L-BFGS with a strong-Wolfe line search, Newton / trust region on the
//!   block-tridiagonal Hessian.
//! - [`posterior`]: Laplace error bars and the smoothed reconstruction.
//! - [`noise_scale`]: automatic choice of the noise scales (Laplace evidence of J);
//!   [`evidence`]: exact type-II maximum likelihood of one row's noise scales and prior.
//! - [`solve`]: the pipeline over rows ([`solve()`]).
//! - [`baselines`]: the thesis' sonar-SLAM baseline; [`metrics`]: RMSE and R².
//! - [`scenario`]: reproducible thesis-like problems (benchmarks, examples).
//! - [`grid`]: Gaussian-weighted seabed gridding with per-cell uncertainty.
//! - [`control`]: progress events, cancellation, deadlines; [`settings`], [`result`], [`error`].
#![allow(non_snake_case)]

pub mod baselines;
pub mod control;
pub mod cost;
pub mod evidence;
pub mod error;
pub mod footprint;
pub mod format;
pub mod gd;
pub mod grid;
pub mod metrics;
pub mod noise_scale;
pub mod posterior;
pub mod preprocess;
pub mod problem;
pub mod result;
pub mod scenario;
pub mod sdp;
pub mod settings;
pub mod smoother;
pub mod solve;
pub mod sysid;
pub mod testing;
pub mod validate;

pub use control::{CancelToken, Control, ProgressEvent, Stage};
pub use error::{EstimatorError, ProblemError, SettingsError};
pub use problem::{LinearSystem, MeasurementNoise, PerStep, Prior, Problem, SdpScaling, StateCovariance};
pub use result::{Estimate, Evaluator, Solution, StopReason};
pub use settings::{GdMethod, GdSettings, NoiseScaleMode, RowMode, SdpSettings, SolveSettings, WarmStart};
pub use solve::solve;
