//! The JSON problem format (docs/problem-format.md): structured form and reference form.
//! OWNER: format helper. Contract (keep these signatures):

use crate::problem::Problem;

/// Which structure the parser recognised (and so which fast path will run).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Structure {
    /// "structured" or "reference".
    pub form: String,
    /// "independent", "propagated" or "dense".
    pub state_covariance: String,
    /// "blocks" or "dense".
    pub measurement_noise: String,
    /// "random_walk" or "dense".
    pub prior: String,
}

/// A parsed problem file.
#[derive(Clone, Debug)]
pub struct ParsedProblem {
    pub problem: Problem,
    pub structure: Structure,
    /// Warnings such as ignored extra fields of the reference form.
    pub warnings: Vec<String>,
}

/// A problem file that cannot be used; `path` is the JSON path of the offending field.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct FormatError {
    pub path: String,
    pub reason: String,
}

/// Parse a problem in either form (the reference form is recognised by its `sigmaV` field).
pub fn parse_problem(value: &serde_json::Value) -> Result<ParsedProblem, FormatError> {
    let _ = value;
    todo!("format helper")
}
