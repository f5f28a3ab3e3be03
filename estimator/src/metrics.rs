//! Accuracy metrics as the thesis reports them.
//!
//! - RMSE: √(mean of (estimate − reference)²);
//! - R²: the **squared Pearson correlation** between estimate and reference (the thesis' R², not
//!   the coefficient of determination 1 − SS_res/SS_tot: it is invariant to an affine change of
//!   the estimate, so it measures shape agreement, not offset or scale).
//!
//! Both skip every pair where either value is non-finite (NaN marks missing data) and need at
//! least 2 remaining pairs. Matrices are n_T × n_y (one column per output); the per-output
//! versions score each column on its own.

use faer::Mat;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a metric could not be computed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MetricError {
    /// Estimate and reference do not have the same length (or shape).
    #[error("`{field}`: estimate has {estimate} values, reference has {reference}")]
    LengthMismatch { field: String, estimate: usize, reference: usize },
    /// Fewer than 2 pairs with both values finite.
    #[error("`{field}`: needs at least 2 pairs with both values finite, found {found}")]
    TooFewPairs { field: String, found: usize },
    /// R² is undefined because the estimate or the reference is constant over the valid pairs.
    #[error("`{field}`: the {which} is constant over the valid pairs, so the correlation is undefined")]
    ZeroVariance { field: String, which: &'static str },
}

/// Scores of one estimate against its reference. `rmse` / `r2` are `None` when undefined (fewer
/// than 2 valid pairs; for `r2` also a constant estimate or reference).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scores {
    /// Root-mean-square error.
    pub rmse: Option<f64>,
    /// Squared Pearson correlation.
    pub r2: Option<f64>,
    /// Number of valid (both finite) pairs used.
    pub n: usize,
}

fn valid_pairs<'a>(estimate: &'a [f64], reference: &'a [f64]) -> impl Iterator<Item = (f64, f64)> + 'a {
    estimate.iter().zip(reference).filter(|(a, b)| a.is_finite() && b.is_finite()).map(|(a, b)| (*a, *b))
}

fn check_lengths(field: &str, estimate: &[f64], reference: &[f64]) -> Result<usize, MetricError> {
    if estimate.len() != reference.len() {
        return Err(MetricError::LengthMismatch {
            field: field.into(),
            estimate: estimate.len(),
            reference: reference.len(),
        });
    }
    let n = valid_pairs(estimate, reference).count();
    if n < 2 {
        return Err(MetricError::TooFewPairs { field: field.into(), found: n });
    }
    Ok(n)
}

fn rmse_named(field: &str, estimate: &[f64], reference: &[f64]) -> Result<f64, MetricError> {
    let n = check_lengths(field, estimate, reference)?;
    let ss: f64 = valid_pairs(estimate, reference).map(|(a, b)| (a - b) * (a - b)).sum();
    Ok((ss / n as f64).sqrt())
}

fn r_squared_named(field: &str, estimate: &[f64], reference: &[f64]) -> Result<f64, MetricError> {
    let n = check_lengths(field, estimate, reference)? as f64;
    let (mut sa, mut sb) = (0.0, 0.0);
    for (a, b) in valid_pairs(estimate, reference) {
        sa += a;
        sb += b;
    }
    let (ma, mb) = (sa / n, sb / n);
    // Two-pass centred sums (no cancellation from large offsets).
    let (mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0);
    for (a, b) in valid_pairs(estimate, reference) {
        let (da, db) = (a - ma, b - mb);
        saa += da * da;
        sbb += db * db;
        sab += da * db;
    }
    // A spread below rounding level of the mean is constant for our purposes.
    let tiny = |s: f64, m: f64| s <= (f64::EPSILON * m.abs()).powi(2) * n || s == 0.0;
    if tiny(saa, ma) {
        return Err(MetricError::ZeroVariance { field: field.into(), which: "estimate" });
    }
    if tiny(sbb, mb) {
        return Err(MetricError::ZeroVariance { field: field.into(), which: "reference" });
    }
    let r = sab / (saa.sqrt() * sbb.sqrt());
    Ok((r * r).min(1.0))
}

/// Root-mean-square error over the pairs where both values are finite.
pub fn rmse(estimate: &[f64], reference: &[f64]) -> Result<f64, MetricError> {
    rmse_named("estimate", estimate, reference)
}

/// R² as the squared Pearson correlation over the pairs where both values are finite.
pub fn r_squared(estimate: &[f64], reference: &[f64]) -> Result<f64, MetricError> {
    r_squared_named("estimate", estimate, reference)
}

/// RMSE and R² together; only a length mismatch is an error, undefined scores are `None`.
pub fn scores(estimate: &[f64], reference: &[f64]) -> Result<Scores, MetricError> {
    scores_named("estimate", estimate, reference)
}

fn scores_named(field: &str, estimate: &[f64], reference: &[f64]) -> Result<Scores, MetricError> {
    if estimate.len() != reference.len() {
        return Err(MetricError::LengthMismatch {
            field: field.into(),
            estimate: estimate.len(),
            reference: reference.len(),
        });
    }
    Ok(Scores {
        rmse: rmse_named(field, estimate, reference).ok(),
        r2: r_squared_named(field, estimate, reference).ok(),
        n: valid_pairs(estimate, reference).count(),
    })
}

/// (estimate column, reference column) per output.
type ColumnPairs = Vec<(Vec<f64>, Vec<f64>)>;

fn columns(estimate: &Mat<f64>, reference: &Mat<f64>) -> Result<ColumnPairs, MetricError> {
    if estimate.nrows() != reference.nrows() || estimate.ncols() != reference.ncols() {
        return Err(MetricError::LengthMismatch {
            field: format!(
                "estimate ({}x{}) vs reference ({}x{})",
                estimate.nrows(),
                estimate.ncols(),
                reference.nrows(),
                reference.ncols()
            ),
            estimate: estimate.nrows() * estimate.ncols(),
            reference: reference.nrows() * reference.ncols(),
        });
    }
    Ok((0..estimate.ncols())
        .map(|j| {
            (
                (0..estimate.nrows()).map(|k| estimate[(k, j)]).collect(),
                (0..reference.nrows()).map(|k| reference[(k, j)]).collect(),
            )
        })
        .collect())
}

/// RMSE of each output (column) of n_T × n_y matrices. The error names the failing column as
/// `output[j]`.
pub fn rmse_per_output(estimate: &Mat<f64>, reference: &Mat<f64>) -> Result<Vec<f64>, MetricError> {
    columns(estimate, reference)?
        .iter()
        .enumerate()
        .map(|(j, (a, b))| rmse_named(&format!("output[{j}]"), a, b))
        .collect()
}

/// R² (squared Pearson correlation) of each output (column) of n_T × n_y matrices.
pub fn r_squared_per_output(estimate: &Mat<f64>, reference: &Mat<f64>) -> Result<Vec<f64>, MetricError> {
    columns(estimate, reference)?
        .iter()
        .enumerate()
        .map(|(j, (a, b))| r_squared_named(&format!("output[{j}]"), a, b))
        .collect()
}

/// [`Scores`] of each output (column); only a shape mismatch is an error.
pub fn scores_per_output(estimate: &Mat<f64>, reference: &Mat<f64>) -> Result<Vec<Scores>, MetricError> {
    columns(estimate, reference)?
        .iter()
        .enumerate()
        .map(|(j, (a, b))| scores_named(&format!("output[{j}]"), a, b))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rmse_by_hand() {
        let e = [1.0, 2.0, 3.0, f64::NAN];
        let r = [1.0, 4.0, 0.0, 5.0];
        // errors 0, -2, 3 over 3 valid pairs.
        let expected = ((0.0 + 4.0 + 9.0) / 3.0f64).sqrt();
        assert!((rmse(&e, &r).unwrap() - expected).abs() < 1e-15);
    }

    #[test]
    fn r_squared_is_squared_pearson_and_affine_invariant() {
        let r: Vec<f64> = (0..50).map(|k| (k as f64 * 0.3).sin() + 0.01 * k as f64).collect();
        let e: Vec<f64> = r.iter().map(|v| -3.0 * v + 7.0).collect();
        assert!((r_squared(&e, &r).unwrap() - 1.0).abs() < 1e-12);
        // Perfect anti-correlation has R² = 1 too (squared), while 1 − SS_res/SS_tot would be
        // far below 0: distinguishes the definitions.
        let noise: Vec<f64> = (0..50).map(|k| ((k * 7919) % 13) as f64 / 13.0 - 0.5).collect();
        let e2: Vec<f64> = r.iter().zip(&noise).map(|(a, n)| a + n).collect();
        // Reference value by the textbook formula r = cov/(σ_a σ_b).
        let n = r.len() as f64;
        let (ma, mb) = (e2.iter().sum::<f64>() / n, r.iter().sum::<f64>() / n);
        let cov: f64 = e2.iter().zip(&r).map(|(a, b)| (a - ma) * (b - mb)).sum();
        let va: f64 = e2.iter().map(|a| (a - ma).powi(2)).sum();
        let vb: f64 = r.iter().map(|b| (b - mb).powi(2)).sum();
        let expected = cov * cov / (va * vb);
        assert!((r_squared(&e2, &r).unwrap() - expected).abs() < 1e-12);
        assert!(expected < 0.99 && expected > 0.5);
    }

    #[test]
    fn offsets_do_not_cancel() {
        let r: Vec<f64> = (0..10).map(|k| 1e8 + k as f64).collect();
        let e: Vec<f64> = (0..10).map(|k| 1e8 + (k as f64) * 2.0).collect();
        assert!((r_squared(&e, &r).unwrap() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn too_few_pairs_and_mismatches_are_typed_errors() {
        assert_eq!(
            rmse(&[1.0, f64::NAN], &[1.0, 2.0]),
            Err(MetricError::TooFewPairs { field: "estimate".into(), found: 1 })
        );
        assert!(matches!(rmse(&[1.0], &[1.0, 2.0]), Err(MetricError::LengthMismatch { .. })));
        assert!(matches!(
            r_squared(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]),
            Err(MetricError::ZeroVariance { which: "estimate", .. })
        ));
        let s = scores(&[1.0, f64::INFINITY], &[1.0, 2.0]).unwrap();
        assert_eq!(s, Scores { rmse: None, r2: None, n: 1 });
    }

    #[test]
    fn per_output_scores_each_column() {
        let e = Mat::from_fn(4, 2, |k, j| if j == 0 { k as f64 } else { 2.0 * k as f64 });
        let r = Mat::from_fn(4, 2, |k, _| k as f64);
        let rm = rmse_per_output(&e, &r).unwrap();
        assert_eq!(rm[0], 0.0);
        assert!((rm[1] - ((0.0 + 1.0 + 4.0 + 9.0) / 4.0f64).sqrt()).abs() < 1e-15);
        let r2 = r_squared_per_output(&e, &r).unwrap();
        assert!((r2[0] - 1.0).abs() < 1e-15 && (r2[1] - 1.0).abs() < 1e-15);
        let bad = Mat::from_fn(4, 2, |k, j| if j == 1 && k > 0 { f64::NAN } else { 1.0 + k as f64 });
        assert_eq!(rmse_per_output(&bad, &r), Err(MetricError::TooFewPairs { field: "output[1]".into(), found: 1 }));
        let s = scores_per_output(&bad, &r).unwrap();
        assert_eq!(s[1].n, 1);
        assert!(s[0].rmse.is_some());
        assert!(matches!(rmse_per_output(&e, &Mat::zeros(3, 2)), Err(MetricError::LengthMismatch { .. })));
    }
}
