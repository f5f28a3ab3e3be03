//! Validation of a [`Problem`] before any work.

use faer::{Mat, Side};

use crate::error::ProblemError;
use crate::problem::{MeasurementNoise, PerStep, Prior, Problem, StateCovariance};

/// Relative tolerance on symmetry: |a_ij − a_ji| ≤ tol · max(1, max|a|).
const SYMMETRY_TOL: f64 = 1e-9;

pub(crate) fn validate(p: &Problem) -> Result<(), ProblemError> {
    let n_t = p.measurements.nrows();
    let n_y = p.measurements.ncols();
    let n_x = p.nominal_state.ncols();
    if n_t == 0 {
        return Err(ProblemError::EmptyHorizon { field: "measurements".into() });
    }
    if n_y == 0 {
        return Err(ProblemError::Invalid { field: "measurements".into(), reason: "needs at least one output (column)".into() });
    }
    if n_x == 0 {
        return Err(ProblemError::Invalid { field: "nominal_state".into(), reason: "needs at least one state (column)".into() });
    }
    if p.nominal_state.nrows() != n_t {
        return Err(ProblemError::Length { field: "nominal_state".into(), expected: n_t, found: p.nominal_state.nrows() });
    }
    finite("nominal_state", None, &p.nominal_state)?;
    for k in 0..n_t {
        for i in 0..n_y {
            let v = p.measurements[(k, i)];
            if v.is_infinite() {
                return Err(ProblemError::NonFinite { field: "measurements".into(), step: Some(k), index: (k, i) });
            }
        }
    }
    if p.n_observed() == 0 {
        return Err(ProblemError::Invalid { field: "measurements".into(), reason: "every sample is missing (NaN)".into() });
    }
    match &p.measurement_noise {
        MeasurementNoise::Blocks(b) => per_step_spd("measurement_noise", b, n_t, n_y)?,
        MeasurementNoise::Dense(m) => spd("measurement_noise", None, m, n_t * n_y)?,
    }
    match &p.state_covariance {
        StateCovariance::Independent { blocks } => per_step_spd("state_covariance.blocks", blocks, n_t, n_x)?,
        StateCovariance::Propagated { transition, initial, process_noise } => {
            spd("state_covariance.initial", None, initial, n_x)?;
            if n_t > 1 {
                per_step_shape("state_covariance.transition", transition, n_t - 1, (n_x, n_x))?;
                per_step_spd("state_covariance.process_noise", process_noise, n_t - 1, n_x)?;
            }
        }
        StateCovariance::Dense(m) => spd("state_covariance", None, m, n_t * n_x)?,
    }
    let n_theta = n_y * n_x;
    match &p.prior {
        Prior::RandomWalk { mean, initial_cov, step_cov } => {
            if mean.nrows() != n_t || mean.ncols() != n_theta {
                return Err(ProblemError::shape("prior.mean", None, (n_t, n_theta), (mean.nrows(), mean.ncols())));
            }
            finite("prior.mean", None, mean)?;
            spd("prior.initial_cov", None, initial_cov, n_theta)?;
            if n_t > 1 {
                per_step_spd("prior.step_cov", step_cov, n_t - 1, n_theta)?;
            }
        }
        Prior::Dense { mean, cov } => {
            if mean.len() != n_t * n_theta {
                return Err(ProblemError::Length { field: "prior.mean".into(), expected: n_t * n_theta, found: mean.len() });
            }
            if let Some(j) = mean.iter().position(|v| !v.is_finite()) {
                return Err(ProblemError::NonFinite { field: "prior.mean".into(), step: None, index: (j, 0) });
            }
            spd("prior.cov", None, cov, n_t * n_theta)?;
        }
    }
    if !p.sdp_scaling.desired_snr.is_finite() {
        return Err(ProblemError::Invalid { field: "sdp.desired_snr".into(), reason: "must be a finite number (dB)".into() });
    }
    if let Some(m) = &p.sdp_scaling.matrix_scale {
        let n = n_t * n_y;
        if m.nrows() != n || m.ncols() != n {
            return Err(ProblemError::shape("sdp.matrix_scale", None, (n, n), (m.nrows(), m.ncols())));
        }
        finite("sdp.matrix_scale", None, m)?;
    }
    Ok(())
}

pub(crate) fn finite(field: &str, step: Option<usize>, m: &Mat<f64>) -> Result<(), ProblemError> {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if !m[(i, j)].is_finite() {
                return Err(ProblemError::NonFinite { field: field.into(), step, index: (i, j) });
            }
        }
    }
    Ok(())
}

fn per_step_shape(field: &str, ps: &PerStep<Mat<f64>>, steps: usize, shape: (usize, usize)) -> Result<(), ProblemError> {
    if let PerStep::Varying(v) = ps {
        if v.len() != steps {
            return Err(ProblemError::Length { field: field.into(), expected: steps, found: v.len() });
        }
    }
    for (k, m) in ps.iter_stored() {
        let step = matches!(ps, PerStep::Varying(_)).then_some(k);
        if (m.nrows(), m.ncols()) != shape {
            return Err(ProblemError::shape(field, step, shape, (m.nrows(), m.ncols())));
        }
        finite(field, step, m)?;
    }
    Ok(())
}

fn per_step_spd(field: &str, ps: &PerStep<Mat<f64>>, steps: usize, n: usize) -> Result<(), ProblemError> {
    if let PerStep::Varying(v) = ps {
        if v.len() != steps {
            return Err(ProblemError::Length { field: field.into(), expected: steps, found: v.len() });
        }
    }
    for (k, m) in ps.iter_stored() {
        let step = matches!(ps, PerStep::Varying(_)).then_some(k);
        spd(field, step, m, n)?;
    }
    Ok(())
}

/// Check that `m` is an n×n finite, symmetric, positive-definite matrix.
pub(crate) fn spd(field: &str, step: Option<usize>, m: &Mat<f64>, n: usize) -> Result<(), ProblemError> {
    if m.nrows() != n || m.ncols() != n {
        return Err(ProblemError::shape(field, step, (n, n), (m.nrows(), m.ncols())));
    }
    finite(field, step, m)?;
    let mut scale: f64 = 1.0;
    for j in 0..n {
        for i in 0..n {
            scale = scale.max(m[(i, j)].abs());
        }
    }
    for j in 0..n {
        for i in 0..j {
            let d = (m[(i, j)] - m[(j, i)]).abs();
            if d > SYMMETRY_TOL * scale {
                return Err(ProblemError::NotSymmetric { field: field.into(), step, index: (i, j), asymmetry: d });
            }
        }
    }
    // Cholesky is the cheap test; the eigenvalue is computed only to report a failure.
    if m.llt(Side::Lower).is_ok() {
        return Ok(());
    }
    let eig = m.self_adjoint_eigenvalues(Side::Lower).map_err(|_| ProblemError::Invalid {
        field: field.into(),
        reason: "eigenvalue computation did not converge".into(),
    })?;
    let min_eigenvalue = eig.first().copied().unwrap_or(f64::NAN);
    Err(ProblemError::NotPositiveDefinite { field: field.into(), step, min_eigenvalue })
}
