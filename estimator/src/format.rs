//! The JSON problem format (`docs/problem-format.md`): the *structured form* and the *reference
//! form*, and the JSON form of a [`Solution`].
//!
//! - [`parse_problem`] reads either form (the reference form is recognised by its `sigmaV`
//!   field); [`parse_problem_with`] / [`with_covariance_model`] also switch the state-covariance
//!   model (the CLI's `--covariance independent|propagated`); [`parse_problem_str`] starts from
//!   JSON text.
//! - In the reference form the dense `sigmaX`, `sigmaV`, `sigmaC` are inspected and, when they
//!   have the structure (block-diagonal, propagated / Markov, random walk) to within a relative
//!   tolerance of [`STRUCTURE_TOL`], replaced by the structured models so that the fast
//!   evaluators run; [`Structure`] says which were taken.
//! - Every error is a [`FormatError`] with the JSON path of the field at fault
//!   (`prior.initial_cov[2][1]`, `measurements[17][0]`, `sigmaX`); the root is `.`.
//! - [`solution_to_json`] is what the CLI prints and the service returns.

use std::collections::BTreeMap;

use faer::linalg::solvers::Solve;
use faer::{Mat, Side};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use serde_json::{Map, Value, json};

use crate::baselines::BaselineError;
use crate::baselines::sonar_slam::{Navigation, SonarSlamSettings};
use crate::error::ProblemError;
use crate::problem::{LinearSystem, MeasurementNoise, PerStep, Prior, Problem, SdpScaling, StateCovariance};
use crate::result::{CostTerms, Estimate, SdpReport, Solution, StopReason};

/// Relative tolerance of the structure recognition of the reference form: two entries count as
/// equal when they differ by at most `STRUCTURE_TOL` times the largest absolute entry of the
/// matrix being inspected.
pub const STRUCTURE_TOL: f64 = 1e-10;

/// The reference form's fields (the MATLAB reference's inputs); any other top-level field of a
/// reference-form file is ignored with a warning.
pub const REFERENCE_FIELDS: [&str; 10] = [
    "sigmaV",
    "sigmaX",
    "sigmaC",
    "nominalX",
    "measuredY",
    "nominalVecC",
    "sizeCk",
    "estimateBias",
    "desiredSnr",
    "matrixScale",
];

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
    /// The validated problem.
    pub problem: Problem,
    /// Which form was read and which structure each covariance has.
    pub structure: Structure,
    /// Warnings such as ignored extra fields of the reference form, or a dense fallback.
    pub warnings: Vec<String>,
    /// Sample times in seconds (structured form's optional `time`; informational).
    pub time: Option<Vec<f64>>,
    /// The structured form's optional `navigation` block: the map run and the test run of the
    /// sonar-SLAM baseline ([`crate::baselines::sonar_slam`]), so that one file can be solved by
    /// every method. `None` in the reference form.
    pub navigation: Option<NavigationPair>,
}

/// The navigation data of the sonar-SLAM baseline in a problem file: the run that makes the map,
/// the run whose seabed is reconstructed, and the baseline's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct NavigationPair {
    /// The earlier run whose filtered positions and ranges make the map (`navigation.map`).
    pub map: Navigation,
    /// The run to reconstruct (`navigation.test`).
    pub test: Navigation,
    /// `navigation.settings`, every field optional ([`SonarSlamSettings`]'s defaults).
    pub settings: SonarSlamSettings,
}

/// A problem file that cannot be used; `path` is the JSON path of the offending field.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{path}: {reason}")]
pub struct FormatError {
    /// JSON path, e.g. `prior.initial_cov[2][1]`; `.` is the whole document.
    pub path: String,
    /// What is wrong and, where possible, what is expected.
    pub reason: String,
}

impl FormatError {
    /// An error at `path`.
    pub fn new(path: impl Into<String>, reason: impl Into<String>) -> Self {
        let path = path.into();
        FormatError {
            path: if path.is_empty() { ".".into() } else { path },
            reason: reason.into(),
        }
    }
}

/// The state-covariance model a structured problem can be switched to (the CLI's
/// `--covariance independent|propagated`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CovarianceModel {
    /// Σ_x = blockdiag(Σ_x0, Σ_w,0, …, Σ_w,n_T−2): state deviations uncorrelated in time.
    Independent,
    /// Σ_x = 𝒜 Σ_wx 𝒜ᵀ with the transitions of `system.A`.
    Propagated,
}

impl CovarianceModel {
    /// "independent" or "propagated".
    pub fn as_str(self) -> &'static str {
        match self {
            CovarianceModel::Independent => "independent",
            CovarianceModel::Propagated => "propagated",
        }
    }
}

impl std::str::FromStr for CovarianceModel {
    type Err = FormatError;
    fn from_str(s: &str) -> Result<Self, FormatError> {
        match s {
            "independent" => Ok(CovarianceModel::Independent),
            "propagated" => Ok(CovarianceModel::Propagated),
            other => Err(FormatError::new(
                "state_noise.model",
                format!("unknown covariance model `{other}`: expected `independent` or `propagated`"),
            )),
        }
    }
}

/// Parse a problem in either form (the reference form is recognised by its `sigmaV` field).
pub fn parse_problem(value: &serde_json::Value) -> Result<ParsedProblem, FormatError> {
    parse_problem_with(value, None)
}

/// Parse a problem, switching its state-covariance model to `model` (see
/// [`parse_problem_with`]).
pub fn with_covariance_model(value: &Value, model: CovarianceModel) -> Result<ParsedProblem, FormatError> {
    parse_problem_with(value, Some(model))
}

/// Parse a problem in either form; `covariance` (when given) overrides the state-covariance
/// model:
/// - structured form: replaces `state_noise.model`; `propagated` needs `system.A`,
///   `state_noise.initial` and `state_noise.process_noise` (an error names what is missing);
/// - reference form: `independent` on a `sigmaX` recognised as propagated uses the blocks
///   [Σ_x0, Σ_w,0, …] (as the structured form defines it); any other change of the recognised
///   model is an error at `sigmaX`.
///
/// A change of model is reported in the warnings.
pub fn parse_problem_with(value: &Value, covariance: Option<CovarianceModel>) -> Result<ParsedProblem, FormatError> {
    let obj = value.as_object().ok_or_else(|| {
        FormatError::new(
            ".",
            format!("a problem must be a JSON object, found {}", kind_of(value)),
        )
    })?;
    if is_reference_form(value) {
        parse_reference(obj, covariance)
    } else {
        parse_structured(value, covariance)
    }
}

/// Parse JSON text (see [`parse_problem_with`]). Syntax errors are reported at path `.` with
/// line and column.
pub fn parse_problem_str(text: &str, covariance: Option<CovarianceModel>) -> Result<ParsedProblem, FormatError> {
    let value: Value = serde_json::from_str(text).map_err(|e| {
        let mut reason = format!("not valid JSON: {e}");
        if text.contains("NaN") || text.contains("Infinity") {
            reason.push_str(" (JSON has no NaN or Infinity: write a missing measurement as null)");
        }
        FormatError::new(".", reason)
    })?;
    parse_problem_with(&value, covariance)
}

/// Whether `value` is in the reference form (an object with a `sigmaV` field).
pub fn is_reference_form(value: &Value) -> bool {
    value.as_object().is_some_and(|o| o.contains_key("sigmaV"))
}

// ---------------------------------------------------------------------------------------------
// Paths and decoding helpers
// ---------------------------------------------------------------------------------------------

fn key(path: &str, k: &str) -> String {
    if path.is_empty() || path == "." {
        k.to_string()
    } else {
        format!("{path}.{k}")
    }
}

fn idx(path: &str, i: usize) -> String {
    format!("{path}[{i}]")
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "a list",
        Value::Object(_) => "an object",
    }
}

/// Deserialize `v` (found at `path`) with serde, reporting the full path of any error.
fn decode<T: DeserializeOwned>(v: &Value, path: &str) -> Result<T, FormatError> {
    serde_path_to_error::deserialize::<_, T>(v).map_err(|e| {
        let inner = e.path().to_string();
        let mut full = if inner == "." || inner.is_empty() {
            path.to_string()
        } else if inner.starts_with('[') {
            format!("{path}{inner}")
        } else {
            key(path, &inner)
        };
        let msg = e.inner().to_string();
        // serde reports unknown and missing fields at the parent object: name the field itself.
        for prefix in ["unknown field `", "missing field `"] {
            if let Some(rest) = msg.strip_prefix(prefix) {
                if let Some(end) = rest.find('`') {
                    let field = &rest[..end];
                    if full != field && !full.ends_with(&format!(".{field}")) {
                        full = key(&full, field);
                    }
                }
            }
        }
        FormatError::new(full, msg)
    })
}

/// A rectangular matrix given as a list of rows, with its shape checked.
fn decode_rows(v: &Value, path: &str, rows: Option<usize>, cols: Option<usize>) -> Result<Mat<f64>, FormatError> {
    if !v.is_array() {
        return Err(FormatError::new(
            path,
            format!("expected a matrix (a list of rows), found {}", kind_of(v)),
        ));
    }
    let r: Vec<Vec<f64>> = decode(v, path)?;
    rows_to_mat(&r, path, rows, cols)
}

fn rows_to_mat(r: &[Vec<f64>], path: &str, rows: Option<usize>, cols: Option<usize>) -> Result<Mat<f64>, FormatError> {
    if let Some(n) = rows {
        if r.len() != n {
            return Err(FormatError::new(path, format!("must have {n} rows, found {}", r.len())));
        }
    }
    if r.is_empty() {
        return Err(FormatError::new(path, "must not be empty"));
    }
    let c = cols.unwrap_or(r[0].len());
    for (i, row) in r.iter().enumerate() {
        if row.len() != c {
            return Err(FormatError::new(
                idx(path, i),
                format!("row must have {c} entries, found {}", row.len()),
            ));
        }
    }
    Ok(Mat::from_fn(r.len(), c, |i, j| r[i][j]))
}

/// How a matrix was written, so validation errors can point into it.
#[derive(Clone, Debug)]
enum Src {
    /// A full matrix at this path: entry (i, j) is `path[i][j]`.
    Matrix(String),
    /// `{"diagonal": [...]}` at this path, with its entries: entry (i, i) is `path.diagonal[i]`.
    Diagonal(String, Vec<f64>),
    /// A scalar shorthand or a computed quantity: no finer path.
    Scalar(String),
    /// A matrix whose flat index j (validation's `(j, 0)`) is entry `[j / cols][j % cols]`.
    Flat(String, usize),
}

impl Src {
    fn path(&self) -> &str {
        match self {
            Src::Matrix(p) | Src::Diagonal(p, _) | Src::Scalar(p) | Src::Flat(p, _) => p,
        }
    }
    fn at(&self, index: Option<(usize, usize)>) -> String {
        match (self, index) {
            (Src::Matrix(p), Some((i, j))) => format!("{p}[{i}][{j}]"),
            (Src::Diagonal(p, _), Some((i, j))) if i == j => format!("{p}.diagonal[{i}]"),
            (Src::Flat(p, c), Some((j, _))) if *c > 0 => format!("{p}[{}][{}]", j / c, j % c),
            (s, _) => s.path().to_string(),
        }
    }
}

/// A square matrix: a number s (s·I), `{"diagonal": [...]}`, or an n×n list of rows.
fn decode_square(v: &Value, path: &str, n: usize) -> Result<(Mat<f64>, Src), FormatError> {
    match v {
        Value::Number(_) => {
            let s: f64 = decode(v, path)?;
            Ok((
                Mat::from_fn(n, n, |i, j| if i == j { s } else { 0.0 }),
                Src::Scalar(path.into()),
            ))
        }
        Value::Object(o) => {
            if let Some(extra) = o.keys().find(|k| k.as_str() != "diagonal") {
                return Err(FormatError::new(
                    key(path, extra),
                    format!("unknown field `{extra}`: the only shorthand object is {{\"diagonal\": [...]}}"),
                ));
            }
            let dv = o
                .get("diagonal")
                .ok_or_else(|| FormatError::new(key(path, "diagonal"), "missing field `diagonal`"))?;
            let dpath = key(path, "diagonal");
            let d: Vec<f64> = decode(dv, &dpath)?;
            if d.len() != n {
                return Err(FormatError::new(
                    dpath,
                    format!("must have {n} entries, found {}", d.len()),
                ));
            }
            Ok((
                Mat::from_fn(n, n, |i, j| if i == j { d[i] } else { 0.0 }),
                Src::Diagonal(path.into(), d),
            ))
        }
        Value::Array(_) => Ok((decode_rows(v, path, Some(n), Some(n))?, Src::Matrix(path.into()))),
        other => Err(FormatError::new(
            path,
            format!(
                "expected a {n}x{n} matrix: a number s (meaning s·I), {{\"diagonal\": [...]}} or a list of {n} rows; found {}",
                kind_of(other)
            ),
        )),
    }
}

/// Whether a list is a per-step list rather than one matrix written as a list of rows: its first
/// entry is not itself a list of numbers.
fn is_per_step_list(v: &Value) -> bool {
    match v {
        Value::Array(items) => match items.first() {
            Some(Value::Array(row)) => matches!(row.first(), Some(Value::Array(_)) | Some(Value::Object(_))),
            Some(Value::Number(_)) | Some(Value::Object(_)) => true,
            _ => false,
        },
        _ => false,
    }
}

/// A matrix given once (same at every step) or as a list of `steps` per-step matrices.
fn decode_per_step(
    v: &Value,
    path: &str,
    steps: usize,
    what: &str,
    elem: &dyn Fn(&Value, &str) -> Result<(Mat<f64>, Src), FormatError>,
) -> Result<(PerStep<Mat<f64>>, Vec<Src>), FormatError> {
    if let Value::Array(items) = v {
        if items.is_empty() {
            return Err(FormatError::new(
                path,
                format!("must not be empty: give one matrix, or {steps} per-step ({what})"),
            ));
        }
    }
    if is_per_step_list(v) {
        let items = v.as_array().expect("checked by is_per_step_list");
        if items.len() != steps {
            return Err(FormatError::new(
                path,
                format!(
                    "a per-step list must have {steps} entries ({what}), found {}",
                    items.len()
                ),
            ));
        }
        let mut mats = Vec::with_capacity(steps);
        let mut srcs = Vec::with_capacity(steps);
        for (k, item) in items.iter().enumerate() {
            let (m, s) = elem(item, &idx(path, k))?;
            mats.push(m);
            srcs.push(s);
        }
        Ok((PerStep::Varying(mats), srcs))
    } else {
        let (m, s) = elem(v, path)?;
        Ok((PerStep::Constant(m), vec![s]))
    }
}

/// A vector: a flat list, or (as MATLAB writes column and row vectors) an n×1 or 1×n matrix.
fn decode_vector<T: DeserializeOwned + Clone>(v: &Value, path: &str) -> Result<Vec<T>, FormatError> {
    match v {
        Value::Array(items) if matches!(items.first(), Some(Value::Array(_))) => {
            let rows: Vec<Vec<T>> = decode(v, path)?;
            if rows.len() == 1 {
                Ok(rows[0].clone())
            } else if let Some(i) = rows.iter().position(|r| r.len() != 1) {
                Err(FormatError::new(
                    idx(path, i),
                    "expected a vector: a flat list, a column (lists of one entry) or a single row",
                ))
            } else {
                Ok(rows.into_iter().map(|mut r| r.remove(0)).collect())
            }
        }
        Value::Array(_) => decode(v, path),
        other => Err(FormatError::new(
            path,
            format!("expected a list of numbers, found {}", kind_of(other)),
        )),
    }
}

fn checked_mul(a: usize, b: usize, path: &str) -> Result<usize, FormatError> {
    a.checked_mul(b)
        .ok_or_else(|| FormatError::new(path, "dimensions are too large"))
}

// ---------------------------------------------------------------------------------------------
// Mapping validation errors to JSON paths
// ---------------------------------------------------------------------------------------------

/// Where a field of [`Problem`] came from in the file.
#[derive(Clone, Debug)]
enum Origin {
    /// Structured form: one source per stored step (one entry for a constant); `list` is the path
    /// of the whole (per-step) value.
    Steps { list: String, srcs: Vec<Src> },
    /// Reference form: block `first + k` (of size `size`) on the diagonal of the dense matrix at
    /// `path` (k = the validation error's step, 0 when absent).
    Block { path: String, size: usize, first: usize },
    /// Reference form: the dense matrix at `path`, indexed directly.
    Whole { path: String },
    /// A value derived from the field at `path` (no finer path).
    Field { path: String },
    /// Reference form: a flat vector at `path`; validation index (r, c) is entry r·cols + c.
    Flat { path: String, cols: usize },
}

type Origins = BTreeMap<&'static str, Origin>;

fn error_parts(e: &ProblemError) -> (Option<usize>, Option<(usize, usize)>) {
    match e {
        ProblemError::Shape { step, .. } | ProblemError::NotPositiveDefinite { step, .. } => (*step, None),
        ProblemError::NonFinite { step, index, .. } | ProblemError::NotSymmetric { step, index, .. } => {
            (*step, Some(*index))
        }
        _ => (None, None),
    }
}

/// Turn a validation error into a [`FormatError`] at the path the offending value came from.
fn locate(e: &ProblemError, origins: &Origins) -> FormatError {
    let reason = e.to_string();
    let (step, index) = error_parts(e);
    let Some(origin) = origins.get(e.field()) else {
        return FormatError::new(e.field(), reason);
    };
    match origin {
        Origin::Steps { list, srcs } => {
            if matches!(e, ProblemError::Length { .. }) {
                return FormatError::new(list.clone(), reason);
            }
            let src = match step {
                Some(k) if srcs.len() > 1 => srcs.get(k),
                _ => srcs.first(),
            };
            // A diagonal that is not positive definite: point at its first entry <= 0.
            let index = match (src, e) {
                (Some(Src::Diagonal(_, d)), ProblemError::NotPositiveDefinite { .. }) => {
                    d.iter().position(|x| !(*x > 0.0)).map(|i| (i, i)).or(index)
                }
                _ => index,
            };
            match src {
                Some(s) => FormatError::new(s.at(index), reason),
                None => FormatError::new(list.clone(), reason),
            }
        }
        Origin::Block { path, size, first } => {
            let b = first + step.unwrap_or(0);
            match index {
                Some((i, j)) => FormatError::new(format!("{path}[{}][{}]", b * size + i, b * size + j), reason),
                None => FormatError::new(
                    path.clone(),
                    format!(
                        "{reason} (diagonal block {b}: rows and columns {}..{})",
                        b * size,
                        (b + 1) * size
                    ),
                ),
            }
        }
        Origin::Whole { path } => match index {
            Some((i, j)) => FormatError::new(format!("{path}[{i}][{j}]"), reason),
            None => FormatError::new(path.clone(), reason),
        },
        Origin::Field { path } => FormatError::new(path.clone(), reason),
        Origin::Flat { path, cols } => match index {
            Some((r, c)) => FormatError::new(format!("{path}[{}]", r * cols + c), reason),
            None => FormatError::new(path.clone(), reason),
        },
    }
}

fn steps_origin(list: &str, srcs: Vec<Src>) -> Origin {
    Origin::Steps {
        list: list.to_string(),
        srcs,
    }
}

// ---------------------------------------------------------------------------------------------
// Structured form
// ---------------------------------------------------------------------------------------------

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStructured {
    #[serde(default)]
    #[allow(dead_code)]
    name: Option<String>,
    #[serde(default)]
    #[allow(dead_code)]
    description: Option<String>,
    measurements: Vec<Vec<Option<f64>>>,
    #[serde(default)]
    time: Option<Vec<f64>>,
    #[serde(default)]
    nominal_state: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    system: Option<RawSystem>,
    #[serde(default)]
    inputs: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    initial_state: Option<Vec<f64>>,
    state_noise: RawStateNoise,
    measurement_noise: Value,
    prior: RawPrior,
    #[serde(default)]
    estimate_bias: bool,
    #[serde(default)]
    sdp: Option<RawSdp>,
    #[serde(default)]
    navigation: Option<Value>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSystem {
    A: Value,
    #[serde(default)]
    B: Option<Value>,
    #[serde(default)]
    dt: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStateNoise {
    model: String,
    #[serde(default)]
    initial: Option<Value>,
    #[serde(default)]
    process_noise: Option<Value>,
    #[serde(default)]
    blocks: Option<Value>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPrior {
    kind: String,
    #[serde(default)]
    initial_mean: Option<Vec<f64>>,
    #[serde(default)]
    mean: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    drift: Option<Vec<f64>>,
    #[serde(default)]
    initial_cov: Option<Value>,
    #[serde(default)]
    step_cov: Option<Value>,
    #[serde(default)]
    cov: Option<Value>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSdp {
    #[serde(default)]
    desired_snr: Option<f64>,
    #[serde(default)]
    matrix_scale: Option<Value>,
}

/// Treat an explicit `null` like an absent optional field.
fn present(v: &Option<Value>) -> Option<&Value> {
    v.as_ref().filter(|v| !v.is_null())
}

fn parse_structured(value: &Value, covariance: Option<CovarianceModel>) -> Result<ParsedProblem, FormatError> {
    let raw: RawStructured = decode(value, "")?;
    let mut warnings = Vec::new();
    let mut origins: Origins = BTreeMap::new();

    // Measurements: n_T × n_y, null = missing.
    let n_t = raw.measurements.len();
    if n_t == 0 {
        return Err(FormatError::new("measurements", "needs at least one step (n_T >= 1)"));
    }
    let n_y = raw.measurements[0].len();
    if n_y == 0 {
        return Err(FormatError::new(
            "measurements[0]",
            "needs at least one output (n_y >= 1)",
        ));
    }
    for (k, row) in raw.measurements.iter().enumerate() {
        if row.len() != n_y {
            return Err(FormatError::new(
                idx("measurements", k),
                format!(
                    "must have {n_y} entries (n_y, the length of measurements[0]), found {}",
                    row.len()
                ),
            ));
        }
    }
    let measurements = Mat::from_fn(n_t, n_y, |k, i| raw.measurements[k][i].unwrap_or(f64::NAN));
    origins.insert(
        "measurements",
        steps_origin("measurements", vec![Src::Matrix("measurements".into())]),
    );

    if let Some(t) = &raw.time {
        if t.len() != n_t {
            return Err(FormatError::new(
                "time",
                format!("must have n_T = {n_t} entries, found {}", t.len()),
            ));
        }
    }

    // The system (transitions, and the nominal state when it is not given).
    let steps1 = n_t.saturating_sub(1);
    let per_step_text = format!("n_T - 1 = {steps1}, for k = 0 .. n_T - 2");
    let n_x = match (&raw.nominal_state, &raw.initial_state) {
        (Some(ns), _) => ns.first().map_or(0, |r| r.len()),
        (None, Some(x0)) => x0.len(),
        (None, None) => {
            return Err(FormatError::new(
                "nominal_state",
                "missing: give nominal_state, or system (A, B) with inputs and initial_state",
            ));
        }
    };
    if n_x == 0 {
        let p = if raw.nominal_state.is_some() {
            "nominal_state[0]"
        } else {
            "initial_state"
        };
        return Err(FormatError::new(p, "needs at least one state (n_x >= 1)"));
    }
    let square_elem = |n: usize| move |v: &Value, p: &str| decode_square(v, p, n);
    let transitions = match &raw.system {
        Some(sys) => {
            let (a, srcs) = decode_per_step(&sys.A, "system.A", steps1, &per_step_text, &square_elem(n_x))?;
            if let Some(dt) = sys.dt {
                if !(dt > 0.0) {
                    return Err(FormatError::new("system.dt", "must be a positive number of seconds"));
                }
            }
            Some((a, srcs))
        }
        None => None,
    };
    let nominal_state = if let Some(ns) = &raw.nominal_state {
        if raw.inputs.is_some() {
            return Err(FormatError::new(
                "inputs",
                "not used when nominal_state is given: give one or the other",
            ));
        }
        if raw.initial_state.is_some() {
            return Err(FormatError::new(
                "initial_state",
                "not used when nominal_state is given: give one or the other",
            ));
        }
        if let Some(sys) = &raw.system {
            if present(&sys.B).is_some() {
                warnings.push("system.B is not used: nominal_state is given".to_string());
            }
        }
        let m = rows_to_mat(ns, "nominal_state", Some(n_t), Some(n_x)).map_err(|e| {
            if e.path == "nominal_state" {
                FormatError::new(e.path, format!("{} (one row per step, n_T = {n_t})", e.reason))
            } else {
                e
            }
        })?;
        origins.insert(
            "nominal_state",
            steps_origin("nominal_state", vec![Src::Matrix("nominal_state".into())]),
        );
        m
    } else {
        let x0 = raw.initial_state.as_ref().expect("n_x came from initial_state");
        let sys = raw.system.as_ref().ok_or_else(|| {
            FormatError::new(
                "system",
                "missing: needed to compute the nominal state from inputs and initial_state",
            )
        })?;
        let inputs_raw = raw.inputs.as_ref().ok_or_else(|| {
            FormatError::new(
                "inputs",
                "missing: needed with system and initial_state (n_T lists of n_u numbers)",
            )
        })?;
        let n_u = inputs_raw.first().map_or(0, |r| r.len());
        let inputs = rows_to_mat(inputs_raw, "inputs", Some(n_t), Some(n_u))?;
        let bv = present(&sys.B)
            .ok_or_else(|| FormatError::new("system.B", "missing: needed to compute the nominal state"))?;
        let b_elem =
            |v: &Value, p: &str| decode_rows(v, p, Some(n_x), Some(n_u)).map(|m| (m, Src::Matrix(p.to_string())));
        let (b, b_srcs) = decode_per_step(bv, "system.B", steps1, &per_step_text, &b_elem)?;
        let (a, a_srcs) = transitions.clone().expect("system is present");
        let ls = LinearSystem {
            A: a,
            B: b,
            dt: sys.dt.unwrap_or(1.0),
        };
        let mut sys_origins: Origins = BTreeMap::new();
        sys_origins.insert("system.A", steps_origin("system.A", a_srcs));
        sys_origins.insert("system.B", steps_origin("system.B", b_srcs));
        let ns = ls.nominal_state(x0, &inputs).map_err(|e| locate(&e, &sys_origins))?;
        origins.insert(
            "nominal_state",
            steps_origin("system", vec![Src::Scalar("system".into())]),
        );
        ns
    };

    // State noise.
    let sn = &raw.state_noise;
    let file_model: CovarianceModel = sn.model.parse()?;
    let model = covariance.unwrap_or(file_model);
    if model != file_model {
        warnings.push(format!(
            "state-covariance model overridden: the file says `{}`, using `{}`",
            file_model.as_str(),
            model.as_str()
        ));
    }
    let initial_v = present(&sn.initial);
    let process_v = present(&sn.process_noise);
    let blocks_v = present(&sn.blocks);
    let state_covariance = if let Some(bv) = blocks_v {
        if file_model != CovarianceModel::Independent {
            return Err(FormatError::new(
                "state_noise.blocks",
                "explicit blocks are only used with model `independent`",
            ));
        }
        if model == CovarianceModel::Propagated {
            return Err(FormatError::new(
                "state_noise.blocks",
                "the propagated model needs state_noise.initial and state_noise.process_noise (and system.A); explicit per-step blocks cannot be propagated",
            ));
        }
        for (name, v) in [("initial", initial_v), ("process_noise", process_v)] {
            if v.is_some() {
                return Err(FormatError::new(
                    key("state_noise", name),
                    "not allowed together with state_noise.blocks",
                ));
            }
        }
        let (blocks, srcs) = decode_per_step(
            bv,
            "state_noise.blocks",
            n_t,
            &format!("n_T = {n_t}"),
            &square_elem(n_x),
        )?;
        origins.insert("state_covariance.blocks", steps_origin("state_noise.blocks", srcs));
        StateCovariance::Independent { blocks }
    } else {
        let iv = initial_v.ok_or_else(|| {
            FormatError::new(
                "state_noise.initial",
                "missing: the covariance Σ_x0 of the initial state (or give state_noise.blocks)",
            )
        })?;
        let (initial, initial_src) = decode_square(iv, "state_noise.initial", n_x)?;
        let process = match process_v {
            Some(pv) => Some(decode_per_step(
                pv,
                "state_noise.process_noise",
                steps1,
                &per_step_text,
                &square_elem(n_x),
            )?),
            None if n_t == 1 => None,
            None => {
                return Err(FormatError::new(
                    "state_noise.process_noise",
                    "missing: the process-noise covariance Σ_w",
                ));
            }
        };
        match model {
            CovarianceModel::Independent => {
                let mut blocks = vec![initial];
                let mut srcs = vec![initial_src];
                if let Some((q, qsrcs)) = &process {
                    for k in 0..steps1 {
                        blocks.push(q.at(k).clone());
                        srcs.push(if qsrcs.len() > 1 {
                            qsrcs[k].clone()
                        } else {
                            qsrcs[0].clone()
                        });
                    }
                }
                origins.insert("state_covariance.blocks", steps_origin("state_noise", srcs));
                StateCovariance::Independent {
                    blocks: PerStep::Varying(blocks),
                }
            }
            CovarianceModel::Propagated => {
                let (transition, a_srcs) = match &transitions {
                    Some(t) => t.clone(),
                    None => {
                        return Err(FormatError::new(
                            "system.A",
                            "missing: the propagated state-noise model needs the transitions system.A",
                        ));
                    }
                };
                let (process_noise, q_srcs) = process.unwrap_or((PerStep::Varying(Vec::new()), Vec::new()));
                origins.insert(
                    "state_covariance.initial",
                    steps_origin("state_noise.initial", vec![initial_src]),
                );
                origins.insert("state_covariance.transition", steps_origin("system.A", a_srcs));
                origins.insert(
                    "state_covariance.process_noise",
                    steps_origin("state_noise.process_noise", q_srcs),
                );
                StateCovariance::Propagated {
                    transition,
                    initial,
                    process_noise,
                }
            }
        }
    };

    // Measurement noise.
    let (mn, mn_srcs) = decode_per_step(
        &raw.measurement_noise,
        "measurement_noise",
        n_t,
        &format!("n_T = {n_t}"),
        &square_elem(n_y),
    )?;
    origins.insert("measurement_noise", steps_origin("measurement_noise", mn_srcs));
    let measurement_noise = MeasurementNoise::Blocks(mn);

    // Prior.
    let n_theta = checked_mul(n_y, n_x, "prior")?;
    let pr = &raw.prior;
    let mean = match (&pr.initial_mean, &pr.mean) {
        (Some(_), Some(_)) => {
            return Err(FormatError::new(
                "prior.mean",
                "give either prior.initial_mean or prior.mean, not both",
            ));
        }
        (None, None) => {
            return Err(FormatError::new(
                "prior.initial_mean",
                format!(
                    "missing: give prior.initial_mean (n_θ = {n_theta} numbers, vec(C_0) row-major) or prior.mean (n_T lists of n_θ)"
                ),
            ));
        }
        (Some(m0), None) => {
            if m0.len() != n_theta {
                return Err(FormatError::new(
                    "prior.initial_mean",
                    format!(
                        "must have n_θ = n_y·n_x = {n_theta} entries (vec(C_0) row-major), found {}",
                        m0.len()
                    ),
                ));
            }
            let drift = pr.drift.clone().unwrap_or_else(|| vec![0.0; n_theta]);
            if drift.len() != n_theta {
                return Err(FormatError::new(
                    "prior.drift",
                    format!("must have n_θ = {n_theta} entries, found {}", drift.len()),
                ));
            }
            origins.insert(
                "prior.mean",
                steps_origin("prior.initial_mean", vec![Src::Scalar("prior.initial_mean".into())]),
            );
            Mat::from_fn(n_t, n_theta, |k, i| m0[i] + k as f64 * drift[i])
        }
        (None, Some(m)) => {
            if pr.drift.is_some() {
                return Err(FormatError::new(
                    "prior.drift",
                    "only used with prior.initial_mean (prior.mean gives every step)",
                ));
            }
            let mat = rows_to_mat(m, "prior.mean", Some(n_t), Some(n_theta))?;
            mat
        }
    };
    let prior = match pr.kind.as_str() {
        "random_walk" => {
            if present(&pr.cov).is_some() {
                return Err(FormatError::new(
                    "prior.cov",
                    "not used by kind `random_walk` (give initial_cov and step_cov)",
                ));
            }
            if pr.mean.is_some() {
                origins.insert(
                    "prior.mean",
                    steps_origin("prior.mean", vec![Src::Matrix("prior.mean".into())]),
                );
            }
            let icv = present(&pr.initial_cov)
                .ok_or_else(|| FormatError::new("prior.initial_cov", "missing: the covariance Σ_θ0 of θ_0"))?;
            let (initial_cov, isrc) = decode_square(icv, "prior.initial_cov", n_theta)?;
            origins.insert("prior.initial_cov", steps_origin("prior.initial_cov", vec![isrc]));
            let step_cov = match present(&pr.step_cov) {
                Some(sv) => {
                    let (s, ssrcs) =
                        decode_per_step(sv, "prior.step_cov", steps1, &per_step_text, &square_elem(n_theta))?;
                    origins.insert("prior.step_cov", steps_origin("prior.step_cov", ssrcs));
                    s
                }
                None if n_t == 1 => PerStep::Varying(Vec::new()),
                None => {
                    return Err(FormatError::new(
                        "prior.step_cov",
                        "missing: the random-walk step covariance Σ_η",
                    ));
                }
            };
            Prior::RandomWalk {
                mean,
                initial_cov,
                step_cov,
            }
        }
        "dense" => {
            for (name, v) in [("initial_cov", &pr.initial_cov), ("step_cov", &pr.step_cov)] {
                if present(v).is_some() {
                    return Err(FormatError::new(
                        key("prior", name),
                        "not used by kind `dense` (give cov)",
                    ));
                }
            }
            let n = checked_mul(n_t, n_theta, "prior.cov")?;
            let cv = present(&pr.cov).ok_or_else(|| {
                FormatError::new(
                    "prior.cov",
                    format!("missing: the dense covariance Σ_θ, {n}x{n} (n_T·n_θ)"),
                )
            })?;
            let (cov, csrc) = decode_square(cv, "prior.cov", n)?;
            origins.insert("prior.cov", steps_origin("prior.cov", vec![csrc]));
            if pr.mean.is_some() {
                origins.insert(
                    "prior.mean",
                    steps_origin("prior.mean", vec![Src::Flat("prior.mean".into(), n_theta)]),
                );
            }
            let mut flat = Vec::with_capacity(n);
            for k in 0..n_t {
                for i in 0..n_theta {
                    flat.push(mean[(k, i)]);
                }
            }
            Prior::Dense { mean: flat, cov }
        }
        other => {
            return Err(FormatError::new(
                "prior.kind",
                format!("unknown prior kind `{other}`: expected `random_walk` or `dense`"),
            ));
        }
    };

    // SDP scaling.
    let mut sdp_scaling = SdpScaling::default();
    if let Some(sdp) = &raw.sdp {
        if let Some(s) = sdp.desired_snr {
            sdp_scaling.desired_snr = s;
        }
        if let Some(mv) = present(&sdp.matrix_scale) {
            let n = checked_mul(n_t, n_y, "sdp.matrix_scale")?;
            sdp_scaling.matrix_scale = decode_matrix_scale(mv, "sdp.matrix_scale", n)?;
            origins.insert(
                "sdp.matrix_scale",
                steps_origin("sdp.matrix_scale", vec![Src::Matrix("sdp.matrix_scale".into())]),
            );
        }
    }
    origins.insert(
        "sdp.desired_snr",
        steps_origin("sdp.desired_snr", vec![Src::Scalar("sdp.desired_snr".into())]),
    );

    let structure = Structure {
        form: "structured".into(),
        state_covariance: model.as_str().into(),
        measurement_noise: "blocks".into(),
        prior: pr.kind.clone(),
    };
    let problem = Problem::new(
        nominal_state,
        measurements,
        measurement_noise,
        state_covariance,
        prior,
        raw.estimate_bias,
        sdp_scaling,
    )
    .map_err(|e| locate(&e, &origins))?;
    let navigation = match present(&raw.navigation) {
        Some(v) => Some(parse_navigation(v)?),
        None => None,
    };
    Ok(ParsedProblem {
        problem,
        structure,
        warnings,
        time: raw.time,
        navigation,
    })
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawNavigationPair {
    map: Value,
    test: Value,
    #[serde(default)]
    settings: Option<Value>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawNavigation {
    time: Vec<f64>,
    body_velocity: Value,
    attitude: Value,
    #[serde(default)]
    depth: Option<Vec<Option<f64>>>,
    ranges: Vec<Option<f64>>,
    #[serde(default)]
    initial_position: Option<[f64; 3]>,
}

/// `navigation` of the structured form: `{"map": RUN, "test": RUN, "settings": {...}}`, each RUN
/// `{time, body_velocity (n×3, FRD m/s), attitude (n×3, roll pitch yaw rad), depth?, ranges,
/// initial_position?}` with `null` for a missing sample. Errors carry the JSON path
/// (`navigation.test.ranges[4]`).
fn parse_navigation(v: &Value) -> Result<NavigationPair, FormatError> {
    let raw: RawNavigationPair = decode(v, "navigation")?;
    let settings: SonarSlamSettings = match present(&raw.settings) {
        Some(s) => decode(s, "navigation.settings")?,
        None => SonarSlamSettings::default(),
    };
    settings.validate().map_err(|e| baseline_error("navigation.settings", &e))?;
    let map = parse_navigation_run(&raw.map, "navigation.map")?;
    let test = parse_navigation_run(&raw.test, "navigation.test")?;
    Ok(NavigationPair { map, test, settings })
}

fn parse_navigation_run(v: &Value, path: &str) -> Result<Navigation, FormatError> {
    let raw: RawNavigation = decode(v, path)?;
    let n = raw.time.len();
    let rows = |v: &Value, field: &str| -> Result<Mat<f64>, FormatError> {
        let f = key(path, field);
        let r: Vec<Vec<Option<f64>>> = decode(v, &f)?;
        if r.len() != n {
            return Err(FormatError::new(f, format!("must have {n} rows (one per entry of `time`), found {}", r.len())));
        }
        if let Some(k) = r.iter().position(|row| row.len() != 3) {
            return Err(FormatError::new(idx(&f, k), format!("must have 3 entries, found {}", r[k].len())));
        }
        Ok(Mat::from_fn(n, 3, |k, j| r[k][j].unwrap_or(f64::NAN)))
    };
    let body_velocity = rows(&raw.body_velocity, "body_velocity")?;
    let attitude = rows(&raw.attitude, "attitude")?;
    let list = |v: &[Option<f64>]| v.iter().map(|x| x.unwrap_or(f64::NAN)).collect::<Vec<f64>>();
    let nav = Navigation {
        time: raw.time,
        body_velocity,
        attitude,
        depth: raw.depth.as_deref().map(list),
        ranges: list(&raw.ranges),
        initial_position: raw.initial_position.unwrap_or([0.0; 3]),
    };
    // The baseline's own check (lengths, ordering, finiteness), with its field prefixed.
    nav.validate(path).map_err(|e| baseline_error("", &e))?;
    Ok(nav)
}

/// A baseline error as a format error at `prefix`.`field`[index].
fn baseline_error(prefix: &str, e: &BaselineError) -> FormatError {
    let field = if prefix.is_empty() { e.field().to_string() } else { key(prefix, e.field()) };
    match e {
        BaselineError::Input { index: Some(i), reason, .. } => FormatError::new(idx(&field, *i), reason.clone()),
        BaselineError::Input { reason, .. } | BaselineError::Setting { reason, .. } | BaselineError::Numerical { reason, .. } => {
            FormatError::new(field, reason.clone())
        }
    }
}

/// M: a number s (s·I; exactly 1 means the default identity), `{"diagonal": [...]}` or an n×n
/// matrix (not necessarily symmetric).
fn decode_matrix_scale(v: &Value, path: &str, n: usize) -> Result<Option<Mat<f64>>, FormatError> {
    if let Value::Number(_) = v {
        let s: f64 = decode(v, path)?;
        if s == 1.0 {
            return Ok(None);
        }
    }
    Ok(Some(decode_square(v, path, n)?.0))
}

// ---------------------------------------------------------------------------------------------
// Reference form
// ---------------------------------------------------------------------------------------------

fn parse_reference(
    obj: &Map<String, Value>,
    covariance: Option<CovarianceModel>,
) -> Result<ParsedProblem, FormatError> {
    let mut warnings = Vec::new();
    let extra: Vec<&str> = obj
        .keys()
        .map(String::as_str)
        .filter(|k| !REFERENCE_FIELDS.contains(k))
        .collect();
    if !extra.is_empty() {
        warnings.push(format!(
            "reference form: ignored fields that are not inputs of the MATLAB reference: {}",
            extra.join(", ")
        ));
    }
    let get = |name: &str| -> Result<&Value, FormatError> {
        obj.get(name)
            .filter(|v| !v.is_null())
            .ok_or_else(|| FormatError::new(name, "missing (a required field of the reference form)"))
    };

    // sizeCk = [n_y, n_x].
    let size: Vec<f64> = decode_vector(get("sizeCk")?, "sizeCk")?;
    if size.len() != 2 {
        return Err(FormatError::new(
            "sizeCk",
            format!("must be [n_y, n_x], found {} entries", size.len()),
        ));
    }
    let mut dims = [0usize; 2];
    for (i, &s) in size.iter().enumerate() {
        if !(s >= 1.0 && s.fract() == 0.0 && s <= 1e9) {
            return Err(FormatError::new(
                idx("sizeCk", i),
                format!("must be a positive integer, found {s}"),
            ));
        }
        dims[i] = s as usize;
    }
    let [n_y, n_x] = dims;
    let n_theta = checked_mul(n_y, n_x, "sizeCk")?;

    let y: Vec<Option<f64>> = decode_vector(get("measuredY")?, "measuredY")?;
    if y.is_empty() || y.len() % n_y != 0 {
        return Err(FormatError::new(
            "measuredY",
            format!(
                "length {} must be a positive multiple of n_y = sizeCk[0] = {n_y} (n_T·n_y, time-major)",
                y.len()
            ),
        ));
    }
    let n_t = y.len() / n_y;
    let measurements = Mat::from_fn(n_t, n_y, |k, i| y[k * n_y + i].unwrap_or(f64::NAN));

    let x: Vec<f64> = decode_vector(get("nominalX")?, "nominalX")?;
    let nx_total = checked_mul(n_t, n_x, "nominalX")?;
    if x.len() != nx_total {
        return Err(FormatError::new(
            "nominalX",
            format!(
                "must have n_T·n_x = {n_t}·{n_x} = {nx_total} entries (time-major), found {}",
                x.len()
            ),
        ));
    }
    let nominal_state = Mat::from_fn(n_t, n_x, |k, j| x[k * n_x + j]);

    let c: Vec<f64> = decode_vector(get("nominalVecC")?, "nominalVecC")?;
    let nc_total = checked_mul(n_t, n_theta, "nominalVecC")?;
    if c.len() != nc_total {
        return Err(FormatError::new(
            "nominalVecC",
            format!(
                "must have n_T·n_θ = {n_t}·{n_theta} = {nc_total} entries (time-major, each C_k row-major), found {}",
                c.len()
            ),
        ));
    }

    let ny_total = checked_mul(n_t, n_y, "sigmaV")?;
    let sv = decode_rows(get("sigmaV")?, "sigmaV", Some(ny_total), Some(ny_total))
        .map_err(|e| with_size_note(e, "sigmaV", "n_T·n_y", n_t, n_y, n_x))?;
    let sx = decode_rows(get("sigmaX")?, "sigmaX", Some(nx_total), Some(nx_total))
        .map_err(|e| with_size_note(e, "sigmaX", "n_T·n_x", n_t, n_y, n_x))?;
    let sc = decode_rows(get("sigmaC")?, "sigmaC", Some(nc_total), Some(nc_total))
        .map_err(|e| with_size_note(e, "sigmaC", "n_T·n_θ", n_t, n_y, n_x))?;

    let estimate_bias = match obj.get("estimateBias") {
        None | Some(Value::Null) => false,
        Some(Value::Bool(b)) => *b,
        Some(Value::Number(n)) if n.as_f64() == Some(0.0) => false,
        Some(Value::Number(n)) if n.as_f64() == Some(1.0) => true,
        Some(other) => {
            return Err(FormatError::new(
                "estimateBias",
                format!("must be true/false (or 0/1), found {other}"),
            ));
        }
    };
    let desired_snr = match obj.get("desiredSnr") {
        None | Some(Value::Null) => 15.0,
        Some(v) => decode::<f64>(v, "desiredSnr")?,
    };
    let matrix_scale = match obj.get("matrixScale") {
        None | Some(Value::Null) => None,
        Some(v @ Value::Number(_)) => decode_matrix_scale(v, "matrixScale", ny_total)?,
        Some(v) => Some(decode_rows(v, "matrixScale", Some(ny_total), Some(ny_total))?),
    };

    // Structure recognition.
    let mut origins: Origins = BTreeMap::new();
    origins.insert(
        "measurements",
        Origin::Flat {
            path: "measuredY".into(),
            cols: n_y,
        },
    );
    origins.insert(
        "nominal_state",
        Origin::Flat {
            path: "nominalX".into(),
            cols: n_x,
        },
    );
    origins.insert(
        "sdp.desired_snr",
        Origin::Whole {
            path: "desiredSnr".into(),
        },
    );
    origins.insert(
        "sdp.matrix_scale",
        Origin::Whole {
            path: "matrixScale".into(),
        },
    );

    let (mut state_covariance, mut state_name) = match recognise_state_covariance(&sx, n_t, n_x) {
        Ok(s) => s,
        Err(why) => {
            warnings.push(format!(
                "sigmaX has no recognised structure ({why}): the dense O(n_T³) evaluator will run"
            ));
            (StateCovariance::Dense(sx.clone()), "dense")
        }
    };
    let mut derived_blocks = false;
    if let Some(model) = covariance {
        if model.as_str() != state_name {
            match (&state_covariance, model) {
                (
                    StateCovariance::Propagated {
                        initial, process_noise, ..
                    },
                    CovarianceModel::Independent,
                ) => {
                    let mut blocks = vec![initial.clone()];
                    for k in 0..n_t.saturating_sub(1) {
                        blocks.push(process_noise.at(k).clone());
                    }
                    warnings.push(
                        "state-covariance model overridden: sigmaX is propagated; using the independent model with blocks [Σ_x0, Σ_w,0, …] taken from it".into(),
                    );
                    state_covariance = StateCovariance::Independent {
                        blocks: PerStep::Varying(blocks),
                    };
                    state_name = "independent";
                    derived_blocks = true;
                }
                _ => {
                    return Err(FormatError::new(
                        "sigmaX",
                        format!(
                            "this sigmaX is {state_name}; a reference-form problem cannot be switched to the {} covariance model (it has no system matrices)",
                            model.as_str()
                        ),
                    ));
                }
            }
        }
    }
    match &state_covariance {
        StateCovariance::Independent { .. } if derived_blocks => {
            // Blocks derived from the propagated parts of sigmaX: no finer path than sigmaX.
            origins.insert("state_covariance.blocks", Origin::Field { path: "sigmaX".into() });
        }
        StateCovariance::Independent { .. } => {
            origins.insert(
                "state_covariance.blocks",
                Origin::Block {
                    path: "sigmaX".into(),
                    size: n_x,
                    first: 0,
                },
            );
        }
        StateCovariance::Propagated { .. } => {
            origins.insert(
                "state_covariance.initial",
                Origin::Block {
                    path: "sigmaX".into(),
                    size: n_x,
                    first: 0,
                },
            );
            origins.insert(
                "state_covariance.transition",
                Origin::Block {
                    path: "sigmaX".into(),
                    size: n_x,
                    first: 1,
                },
            );
            origins.insert(
                "state_covariance.process_noise",
                Origin::Block {
                    path: "sigmaX".into(),
                    size: n_x,
                    first: 1,
                },
            );
        }
        StateCovariance::Dense(_) => {
            origins.insert("state_covariance", Origin::Whole { path: "sigmaX".into() });
        }
    }

    let (measurement_noise, noise_name) = match block_diagonal(&sv, n_t, n_y) {
        Ok(blocks) => {
            origins.insert(
                "measurement_noise",
                Origin::Block {
                    path: "sigmaV".into(),
                    size: n_y,
                    first: 0,
                },
            );
            (
                MeasurementNoise::Blocks(collapse(blocks, STRUCTURE_TOL * max_abs(&sv))),
                "blocks",
            )
        }
        Err(why) => {
            warnings.push(format!(
                "sigmaV is not block-diagonal ({why}): the dense O(n_T³) evaluator will run"
            ));
            origins.insert("measurement_noise", Origin::Whole { path: "sigmaV".into() });
            (MeasurementNoise::Dense(sv.clone()), "dense")
        }
    };

    let (prior, prior_name) = match recognise_random_walk(&sc, n_t, n_theta) {
        Ok((initial_cov, step_cov)) => {
            origins.insert(
                "prior.mean",
                Origin::Flat {
                    path: "nominalVecC".into(),
                    cols: n_theta,
                },
            );
            origins.insert(
                "prior.initial_cov",
                Origin::Block {
                    path: "sigmaC".into(),
                    size: n_theta,
                    first: 0,
                },
            );
            origins.insert(
                "prior.step_cov",
                Origin::Block {
                    path: "sigmaC".into(),
                    size: n_theta,
                    first: 1,
                },
            );
            let mean = Mat::from_fn(n_t, n_theta, |k, i| c[k * n_theta + i]);
            (
                Prior::RandomWalk {
                    mean,
                    initial_cov,
                    step_cov,
                },
                "random_walk",
            )
        }
        Err(why) => {
            warnings.push(format!(
                "sigmaC is not a random-walk covariance ({why}): the dense prior is used"
            ));
            origins.insert(
                "prior.mean",
                Origin::Flat {
                    path: "nominalVecC".into(),
                    cols: 1,
                },
            );
            origins.insert("prior.cov", Origin::Whole { path: "sigmaC".into() });
            (
                Prior::Dense {
                    mean: c.clone(),
                    cov: sc.clone(),
                },
                "dense",
            )
        }
    };

    let structure = Structure {
        form: "reference".into(),
        state_covariance: state_name.into(),
        measurement_noise: noise_name.into(),
        prior: prior_name.into(),
    };
    let problem = Problem::new(
        nominal_state,
        measurements,
        measurement_noise,
        state_covariance,
        prior,
        estimate_bias,
        SdpScaling {
            desired_snr,
            matrix_scale,
        },
    )
    .map_err(|e| locate(&e, &origins))?;
    Ok(ParsedProblem {
        problem,
        structure,
        warnings,
        time: None,
        navigation: None,
    })
}

fn with_size_note(e: FormatError, field: &str, what: &str, n_t: usize, n_y: usize, n_x: usize) -> FormatError {
    if e.path == field {
        FormatError::new(
            e.path,
            format!(
                "{} ({what} with n_T = {n_t} from measuredY and sizeCk = [{n_y}, {n_x}])",
                e.reason
            ),
        )
    } else {
        e
    }
}

// ---------------------------------------------------------------------------------------------
// Structure recognition (reference form)
// ---------------------------------------------------------------------------------------------

fn max_abs(m: &Mat<f64>) -> f64 {
    let mut s: f64 = 0.0;
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            s = s.max(m[(i, j)].abs());
        }
    }
    s
}

/// Block (bi, bj) of size `n` of a square matrix.
fn block(m: &Mat<f64>, bi: usize, bj: usize, n: usize) -> Mat<f64> {
    Mat::from_fn(n, n, |i, j| m[(bi * n + i, bj * n + j)])
}

/// Largest |a − b| (NaN if either has a non-finite entry).
fn max_diff(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let mut d: f64 = 0.0;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            let e = (a[(i, j)] - b[(i, j)]).abs();
            if e.is_nan() {
                return f64::NAN;
            }
            d = d.max(e);
        }
    }
    d
}

fn matmul(a: &Mat<f64>, b: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(a.nrows(), b.ncols(), |i, j| {
        (0..a.ncols()).map(|l| a[(i, l)] * b[(l, j)]).sum()
    })
}

fn symmetrize(m: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| 0.5 * (m[(i, j)] + m[(j, i)]))
}

/// `Constant` when every matrix equals the first to within `tol`, else `Varying`.
fn collapse(mats: Vec<Mat<f64>>, tol: f64) -> PerStep<Mat<f64>> {
    let all_equal = mats.iter().all(|m| max_diff(m, &mats[0]) <= tol);
    if all_equal && !mats.is_empty() {
        PerStep::Constant(mats.into_iter().next().expect("non-empty"))
    } else {
        PerStep::Varying(mats)
    }
}

fn check_symmetric(m: &Mat<f64>, tol: f64) -> Result<(), String> {
    for j in 0..m.ncols() {
        for i in 0..j {
            let d = (m[(i, j)] - m[(j, i)]).abs();
            if !(d <= tol) {
                return Err(format!(
                    "not symmetric: entries [{i}][{j}] and [{j}][{i}] differ by {d:e}"
                ));
            }
        }
    }
    Ok(())
}

/// The diagonal blocks of `m` (n_t blocks of size n) when every entry outside them is zero to
/// within the tolerance.
fn block_diagonal(m: &Mat<f64>, n_t: usize, n: usize) -> Result<Vec<Mat<f64>>, String> {
    let tol = STRUCTURE_TOL * max_abs(m);
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if i / n != j / n && !(m[(i, j)].abs() <= tol) {
                return Err(format!(
                    "entry [{i}][{j}] = {:e} is outside the {n}x{n} diagonal blocks",
                    m[(i, j)]
                ));
            }
        }
    }
    Ok((0..n_t).map(|k| block(m, k, k, n)).collect())
}

/// Recognise the structure of a dense Σ_x (`sigmaX`): block-diagonal → independent; propagated
/// (Markov) → transitions A_k = Σ_{k+1,k} Σ_{k,k}⁻¹, initial Σ_{0,0} and process noise
/// Σ_{k+1,k+1} − A_k Σ_{k,k} A_kᵀ, verified by rebuilding every block. `Err` says why neither
/// holds (the caller then uses the dense model).
pub fn recognise_state_covariance(
    sigma_x: &Mat<f64>,
    n_t: usize,
    n_x: usize,
) -> Result<(StateCovariance, &'static str), String> {
    if sigma_x.nrows() != n_t * n_x || sigma_x.ncols() != n_t * n_x || n_x == 0 {
        return Err(format!("expected a {0}x{0} matrix", n_t * n_x));
    }
    let scale = max_abs(sigma_x);
    let tol = STRUCTURE_TOL * scale;
    check_symmetric(sigma_x, tol)?;
    let why_not_blocks = match block_diagonal(sigma_x, n_t, n_x) {
        Ok(blocks) => {
            return Ok((
                StateCovariance::Independent {
                    blocks: collapse(blocks, tol),
                },
                "independent",
            ));
        }
        Err(why) => why,
    };
    // Propagated: A_k = Σ_{k+1,k} Σ_{k,k}⁻¹, i.e. A_kᵀ = Σ_{k,k}⁻¹ Σ_{k+1,k}ᵀ.
    let mut transitions = Vec::with_capacity(n_t.saturating_sub(1));
    for k in 0..n_t.saturating_sub(1) {
        let s_kk = block(sigma_x, k, k, n_x);
        let llt = s_kk.llt(Side::Lower).map_err(|_| {
            format!("not block-diagonal ({why_not_blocks}), and diagonal block {k} is not positive definite")
        })?;
        let s_next = block(sigma_x, k + 1, k, n_x);
        let at = llt.solve(s_next.transpose());
        transitions.push(at.transpose().to_owned());
    }
    for j in 0..n_t {
        let mut rebuilt = block(sigma_x, j, j, n_x);
        for i in j + 1..n_t {
            rebuilt = matmul(&transitions[i - 1], &rebuilt);
            let d = max_diff(&rebuilt, &block(sigma_x, i, j, n_x));
            if !(d <= tol) {
                return Err(format!(
                    "not block-diagonal ({why_not_blocks}), and not propagated: block ({i}, {j}) differs from A_{}⋯A_{j} Σ_{{{j},{j}}} by {d:e} (tolerance {tol:e})",
                    i - 1
                ));
            }
        }
    }
    let mut process = Vec::with_capacity(n_t.saturating_sub(1));
    for (k, a) in transitions.iter().enumerate() {
        let s_kk = block(sigma_x, k, k, n_x);
        let pred = matmul(&matmul(a, &s_kk), &a.transpose().to_owned());
        let q = symmetrize(&(block(sigma_x, k + 1, k + 1, n_x) - pred));
        if q.llt(Side::Lower).is_err() {
            return Err(format!(
                "propagated, but the implied process noise Σ_{{{0},{0}}} − A_{1} Σ_{{{1},{1}}} A_{1}ᵀ at step {1} is not positive definite",
                k + 1,
                k
            ));
        }
        process.push(q);
    }
    let a_tol = STRUCTURE_TOL * transitions.iter().map(max_abs).fold(0.0, f64::max);
    let (transition, process_noise) = if n_t > 1 {
        (collapse(transitions, a_tol), collapse(process, tol))
    } else {
        (PerStep::Varying(Vec::new()), PerStep::Varying(Vec::new()))
    };
    Ok((
        StateCovariance::Propagated {
            transition,
            initial: block(sigma_x, 0, 0, n_x),
            process_noise,
        },
        "propagated",
    ))
}

/// Recognise a random-walk prior covariance (`sigmaC`): cov(θ_i, θ_j) = Σ_{m,m} with
/// m = min(i, j), and Σ_η,k = Σ_{k+1,k+1} − Σ_{k,k} positive definite. Returns (Σ_θ0, Σ_η,k).
pub fn recognise_random_walk(
    sigma_c: &Mat<f64>,
    n_t: usize,
    n_theta: usize,
) -> Result<(Mat<f64>, PerStep<Mat<f64>>), String> {
    if sigma_c.nrows() != n_t * n_theta || sigma_c.ncols() != n_t * n_theta || n_theta == 0 {
        return Err(format!("expected a {0}x{0} matrix", n_t * n_theta));
    }
    let tol = STRUCTURE_TOL * max_abs(sigma_c);
    check_symmetric(sigma_c, tol)?;
    let diag: Vec<Mat<f64>> = (0..n_t).map(|k| block(sigma_c, k, k, n_theta)).collect();
    for i in 0..n_t {
        for j in 0..n_t {
            if i == j {
                continue;
            }
            let d = max_diff(&block(sigma_c, i, j, n_theta), &diag[i.min(j)]);
            if !(d <= tol) {
                return Err(format!(
                    "block ({i}, {j}) differs from Σ_{{{0},{0}}} by {d:e} (tolerance {tol:e})",
                    i.min(j)
                ));
            }
        }
    }
    let mut steps = Vec::with_capacity(n_t.saturating_sub(1));
    for k in 0..n_t.saturating_sub(1) {
        let s = symmetrize(&(&diag[k + 1] - &diag[k]));
        if s.llt(Side::Lower).is_err() {
            return Err(format!(
                "the increment Σ_{{{0},{0}}} − Σ_{{{1},{1}}} of the diagonal blocks is not positive definite",
                k + 1,
                k
            ));
        }
        steps.push(s);
    }
    let step_cov = if steps.is_empty() {
        PerStep::Varying(Vec::new())
    } else {
        collapse(steps, tol)
    };
    Ok((diag[0].clone(), step_cov))
}

// ---------------------------------------------------------------------------------------------
// Dense rebuilds (for tests and for checking a recognised structure)
// ---------------------------------------------------------------------------------------------

/// The dense (n_T·n_x)² Σ_x of a state-covariance model (Σ_x = 𝒜 Σ_wx 𝒜ᵀ for the propagated
/// model).
pub fn dense_state_covariance(sc: &StateCovariance, n_t: usize, n_x: usize) -> Mat<f64> {
    let n = n_t * n_x;
    let mut out = Mat::zeros(n, n);
    let put = |out: &mut Mat<f64>, bi: usize, bj: usize, m: &Mat<f64>| {
        for i in 0..n_x {
            for j in 0..n_x {
                out[(bi * n_x + i, bj * n_x + j)] = m[(i, j)];
            }
        }
    };
    match sc {
        StateCovariance::Independent { blocks } => {
            for k in 0..n_t {
                put(&mut out, k, k, blocks.at(k));
            }
        }
        StateCovariance::Propagated {
            transition,
            initial,
            process_noise,
        } => {
            // Diagonal blocks P_{k+1} = A_k P_k A_kᵀ + Q_k; below them Σ_{i,j} = A_{i−1} Σ_{i−1,j}.
            let mut diag = vec![initial.clone()];
            for k in 0..n_t.saturating_sub(1) {
                let a = transition.at(k);
                let p = &matmul(&matmul(a, &diag[k]), &a.transpose().to_owned()) + process_noise.at(k);
                diag.push(p);
            }
            for j in 0..n_t {
                let mut b = diag[j].clone();
                put(&mut out, j, j, &b);
                for i in j + 1..n_t {
                    b = matmul(transition.at(i - 1), &b);
                    put(&mut out, i, j, &b);
                    put(&mut out, j, i, &b.transpose().to_owned());
                }
            }
        }
        StateCovariance::Dense(m) => out = m.clone(),
    }
    out
}

/// The dense (n_T·n_y)² Σ_v.
pub fn dense_measurement_noise(mn: &MeasurementNoise, n_t: usize, n_y: usize) -> Mat<f64> {
    match mn {
        MeasurementNoise::Dense(m) => m.clone(),
        MeasurementNoise::Blocks(_) => {
            let mut out = Mat::zeros(n_t * n_y, n_t * n_y);
            for k in 0..n_t {
                let b = mn.block(k, n_y);
                for i in 0..n_y {
                    for j in 0..n_y {
                        out[(k * n_y + i, k * n_y + j)] = b[(i, j)];
                    }
                }
            }
            out
        }
    }
}

/// The dense prior covariance Σ_θ = 𝒟 Σ_η 𝒟ᵀ ((n_T·n_θ)²) and mean (time-major).
pub fn dense_prior(prior: &Prior, n_t: usize, n_theta: usize) -> (Vec<f64>, Mat<f64>) {
    match prior {
        Prior::Dense { mean, cov } => (mean.clone(), cov.clone()),
        Prior::RandomWalk {
            initial_cov, step_cov, ..
        } => {
            let mut diag = vec![initial_cov.clone()];
            for k in 0..n_t.saturating_sub(1) {
                let next = &diag[k] + step_cov.at(k);
                diag.push(next);
            }
            let mut out = Mat::zeros(n_t * n_theta, n_t * n_theta);
            for a in 0..n_t {
                for b in 0..n_t {
                    let m = &diag[a.min(b)];
                    for i in 0..n_theta {
                        for j in 0..n_theta {
                            out[(a * n_theta + i, b * n_theta + j)] = m[(i, j)];
                        }
                    }
                }
            }
            (prior.mean_vector(), out)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Output
// ---------------------------------------------------------------------------------------------

fn num(x: f64) -> Value {
    Value::from(x)
}

/// A matrix as a list of rows (non-finite entries become `null`).
pub fn mat_to_json(m: &Mat<f64>) -> Value {
    Value::Array(
        (0..m.nrows())
            .map(|i| Value::Array((0..m.ncols()).map(|j| num(m[(i, j)])).collect()))
            .collect(),
    )
}

fn opt_mat(m: &Option<Mat<f64>>) -> Value {
    m.as_ref().map_or(Value::Null, mat_to_json)
}

fn terms_json(t: &CostTerms) -> Value {
    json!({ "logdet": num(t.logdet), "residual": num(t.residual), "prior": num(t.prior) })
}

fn sdp_json(r: &SdpReport) -> Value {
    json!({
        "objective": num(r.objective),
        "status": r.status,
        "iterations": r.iterations,
        "batch_size": r.batch_size,
        "batches": r.batches,
        "solve_time_s": num(r.solve_time_s),
    })
}

fn to_value<T: serde::Serialize>(t: &T) -> Value {
    serde_json::to_value(t).unwrap_or(Value::Null)
}

/// Rank of an SDP status: higher is worse.
fn sdp_status_rank(s: &str) -> u8 {
    match s {
        "Solved" => 0,
        "AlmostSolved" => 1,
        _ => 2,
    }
}

/// Rank of a stop reason: higher is less satisfactory.
fn stop_rank(s: StopReason) -> u8 {
    match s {
        StopReason::NotRun => 0,
        StopReason::GradientTolerance => 1,
        StopReason::CostTolerance => 2,
        StopReason::NoProgress => 3,
        StopReason::MaxIterations => 4,
        StopReason::TimeLimit => 5,
    }
}

/// The common value of the parts, or "mixed".
fn common(values: impl Iterator<Item = Value>) -> Value {
    let v: Vec<Value> = values.collect();
    match v.first() {
        Some(f) if v.iter().all(|x| x == f) => f.clone(),
        Some(_) => Value::String("mixed".into()),
        None => Value::Null,
    }
}

/// Every warm start GD ran from (one, or each candidate of a multi-start in the order tried):
/// its name, J at the start and after GD, GD's iterations and the two stages' seconds. The part's
/// `warm_start` names the one kept (the lowest final J).
pub fn starts_json(starts: &[crate::result::StartOutcome]) -> Value {
    Value::Array(
        starts
            .iter()
            .map(|s| {
                json!({
                    "warm_start": s.warm_start,
                    "cost_warm_start": num(s.cost_warm_start),
                    "cost": num(s.cost),
                    "iterations": s.iterations,
                    "warm_start_s": num(s.warm_start_s),
                    "gd_s": num(s.gd_s),
                })
            })
            .collect(),
    )
}

fn part_json(p: &Estimate) -> Value {
    json!({
        "rows": p.rows,
        "theta": mat_to_json(&p.theta),
        "theta_std": opt_mat(&p.theta_std),
        "bias": p.bias.iter().map(|&b| num(b)).collect::<Vec<_>>(),
        "cost": num(p.cost),
        "cost_warm_start": num(p.cost_warm_start),
        "cost_terms": terms_json(&p.cost_terms),
        "sdp": p.sdp.as_ref().map_or(Value::Null, sdp_json),
        "warm_start": p.warm_start,
        "evaluator": to_value(&p.evaluator),
        "iterations": p.iterations,
        "stop_reason": to_value(&p.stop_reason),
        "gradient_norm": num(p.gradient_norm),
        "posterior_note": p.posterior_note,
        "noise_scale": p.noise_scale.as_ref().map_or(Value::Null, to_value),
        "starts": starts_json(&p.starts),
        "timings_s": {
            "warm_start": num(p.timings.warm_start_s),
            "gd": num(p.timings.gd_s),
            "posterior": num(p.timings.posterior_s),
            "total": num(p.timings.total_s),
        },
    })
}

/// The `navigation` block of the structured form for `pair` (the inverse of its parser: NaN
/// becomes `null`).
pub fn navigation_to_json(pair: &NavigationPair) -> Value {
    let run = |n: &Navigation| {
        let list = |v: &[f64]| v.iter().map(|x| num(*x)).collect::<Vec<_>>();
        let mut o = Map::new();
        o.insert("time".into(), Value::Array(list(&n.time)));
        o.insert("body_velocity".into(), mat_to_json(&n.body_velocity));
        o.insert("attitude".into(), mat_to_json(&n.attitude));
        if let Some(d) = &n.depth {
            o.insert("depth".into(), Value::Array(list(d)));
        }
        o.insert("ranges".into(), Value::Array(list(&n.ranges)));
        o.insert("initial_position".into(), Value::Array(list(&n.initial_position)));
        Value::Object(o)
    };
    json!({"map": run(&pair.map), "test": run(&pair.test), "settings": to_value(&pair.settings)})
}

/// The JSON form of a sonar-SLAM reconstruction (what `sdpgd-server estimate --method
/// sonar-slam` prints and the service's `sonar-slam` process returns): `positions` (n × 3, the
/// test run's Kalman-filtered NED positions), `ranges` (the range looked up in the map at each),
/// `filtered_map` (whether the map's ranges were low-passed) and the `settings` used. Non-finite
/// numbers are written as null.
pub fn sonar_slam_to_json(result: &crate::baselines::sonar_slam::SonarSlamResult, settings: &SonarSlamSettings) -> Value {
    json!({
        "positions": mat_to_json(&result.positions),
        "ranges": result.ranges.iter().map(|x| num(*x)).collect::<Vec<_>>(),
        "filtered_map": result.filtered_map,
        "settings": to_value(settings),
    })
}

/// The JSON form of a solution (documented field by field in `docs/problem-format.md`,
/// "Output"). Shapes: `theta` n_T lists of n_θ (vec(C_k) row-major), `output_maps` n_T lists of
/// n_y×n_x matrices, `predicted` / `smoothed` (and their `_std`, or null) n_T lists of n_y.
/// Totals over the parts (rows solved separately): `cost`, `cost_warm_start`, `cost_terms`,
/// `iterations`, SDP objective / iterations / batches; `stop_reason` is the least satisfactory
/// of the parts', `sdp.status` the worst; `evaluator` and `warm_start` are the parts' common
/// value or "mixed". Non-finite numbers are written as null.
pub fn solution_to_json(solution: &Solution, problem: &Problem, structure: &Structure, warnings: &[String]) -> Value {
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let n_theta = n_y * n_x;
    let parts = &solution.parts;
    let output_maps: Vec<Value> = (0..n_t.min(solution.theta.nrows()))
        .map(|k| {
            Value::Array(
                (0..n_y)
                    .map(|i| {
                        Value::Array(
                            (0..n_x)
                                .map(|j| {
                                    let c = i * n_x + j;
                                    num(if c < solution.theta.ncols() {
                                        solution.theta[(k, c)]
                                    } else {
                                        f64::NAN
                                    })
                                })
                                .collect(),
                        )
                    })
                    .collect(),
            )
        })
        .collect();
    // θ standard deviation stacked from the parts (each part's θ covers its rows).
    let theta_std = if !parts.is_empty() && parts.iter().all(|p| p.theta_std.is_some()) {
        let mut m = Mat::from_fn(n_t, n_theta, |_, _| f64::NAN);
        for p in parts {
            let s = p.theta_std.as_ref().expect("checked");
            for (local, &row) in p.rows.iter().enumerate() {
                for k in 0..n_t.min(s.nrows()) {
                    for j in 0..n_x {
                        let (dst, src) = (row * n_x + j, local * n_x + j);
                        if dst < n_theta && src < s.ncols() {
                            m[(k, dst)] = s[(k, src)];
                        }
                    }
                }
            }
        }
        mat_to_json(&m)
    } else {
        Value::Null
    };
    let terms = parts.iter().fold(CostTerms::default(), |acc, p| CostTerms {
        logdet: acc.logdet + p.cost_terms.logdet,
        residual: acc.residual + p.cost_terms.residual,
        prior: acc.prior + p.cost_terms.prior,
    });
    let reports: Vec<&SdpReport> = parts.iter().filter_map(|p| p.sdp.as_ref()).collect();
    let sdp = if reports.is_empty() {
        Value::Null
    } else {
        let worst = reports
            .iter()
            .max_by_key(|r| sdp_status_rank(&r.status))
            .expect("non-empty");
        json!({
            "objective": num(reports.iter().map(|r| r.objective).sum()),
            "status": worst.status,
            "iterations": reports.iter().map(|r| r.iterations as u64).sum::<u64>(),
            "batch_size": common(reports.iter().map(|r| to_value(&r.batch_size))),
            "batches": reports.iter().map(|r| r.batches).sum::<usize>(),
            "solve_time_s": num(reports.iter().map(|r| r.solve_time_s).sum()),
        })
    };
    let stop = parts.iter().map(|p| p.stop_reason).max_by_key(|s| stop_rank(*s));
    json!({
        "dimensions": { "n_t": n_t, "n_x": n_x, "n_y": n_y, "n_theta": n_theta },
        "theta": mat_to_json(&solution.theta),
        "theta_std": theta_std,
        "output_maps": output_maps,
        "bias": solution.bias.iter().map(|&b| num(b)).collect::<Vec<_>>(),
        "predicted": mat_to_json(&solution.predicted),
        "smoothed": mat_to_json(&solution.smoothed),
        "predicted_std": opt_mat(&solution.predicted_std),
        "smoothed_std": opt_mat(&solution.smoothed_std),
        "cost": num(solution.cost),
        "cost_warm_start": num(solution.cost_warm_start),
        "cost_terms": terms_json(&terms),
        "sdp": sdp,
        "iterations": parts.iter().map(|p| p.iterations).sum::<usize>(),
        "stop_reason": stop.map_or(Value::Null, |s| to_value(&s)),
        "gradient_norm": num(parts.iter().map(|p| p.gradient_norm).fold(0.0, f64::max)),
        "timings_s": {
            "warm_start": num(solution.timings.warm_start_s),
            "gd": num(solution.timings.gd_s),
            "posterior": num(solution.timings.posterior_s),
            "total": num(solution.timings.total_s),
        },
        "evaluator": common(parts.iter().map(|p| to_value(&p.evaluator))),
        "warm_start": common(parts.iter().map(|p| Value::String(p.warm_start.clone()))),
        "structure": to_value(structure),
        "warnings": warnings,
        "parts": parts.iter().map(part_json).collect::<Vec<_>>(),
    })
}

// ---------------------------------------------------------------------------------------------
// Writing problems
// ---------------------------------------------------------------------------------------------

fn per_step_json(ps: &PerStep<Mat<f64>>) -> Value {
    match ps {
        PerStep::Constant(m) => mat_to_json(m),
        PerStep::Varying(v) => Value::Array(v.iter().map(mat_to_json).collect()),
    }
}

/// A problem in the structured form; [`parse_problem`] reads it back to the same [`Problem`]
/// (bit for bit: serde_json writes the shortest representation that round-trips).
/// Independent blocks are written as `state_noise.blocks`, the propagated model's transitions as
/// `system.A` (with the nominal state given explicitly). Errors when the problem has a dense
/// Σ_x or Σ_v, which only the reference form can hold (use [`problem_to_reference_json`]). (A
/// one-step propagated problem has no transitions; it is written with `system.A` = I, which
/// reads back as an equivalent constant transition.)
pub fn problem_to_structured_json(problem: &Problem) -> Result<Value, FormatError> {
    let n_t = problem.n_t();
    let mut out = Map::new();
    out.insert(
        "measurements".into(),
        Value::Array(
            (0..n_t)
                .map(|k| {
                    Value::Array(
                        (0..problem.n_y())
                            .map(|i| {
                                let y = problem.measurements[(k, i)];
                                if y.is_finite() { num(y) } else { Value::Null }
                            })
                            .collect(),
                    )
                })
                .collect(),
        ),
    );
    out.insert("nominal_state".into(), mat_to_json(&problem.nominal_state));
    let empty = |ps: &PerStep<Mat<f64>>| matches!(ps, PerStep::Varying(v) if v.is_empty());
    match &problem.state_covariance {
        StateCovariance::Independent { blocks } => {
            out.insert(
                "state_noise".into(),
                json!({ "model": "independent", "blocks": per_step_json(blocks) }),
            );
        }
        StateCovariance::Propagated {
            transition,
            initial,
            process_noise,
        } => {
            let mut sn = Map::new();
            sn.insert("model".into(), json!("propagated"));
            sn.insert("initial".into(), mat_to_json(initial));
            if !empty(process_noise) {
                sn.insert("process_noise".into(), per_step_json(process_noise));
            }
            out.insert("state_noise".into(), Value::Object(sn));
            let a = if empty(transition) {
                mat_to_json(&Mat::<f64>::identity(problem.n_x(), problem.n_x()))
            } else {
                per_step_json(transition)
            };
            out.insert("system".into(), json!({ "A": a }));
        }
        StateCovariance::Dense(_) => {
            return Err(FormatError::new(
                "state_noise",
                "a dense Σ_x has no structured form: write the reference form (sigmaX) instead",
            ));
        }
    }
    match &problem.measurement_noise {
        MeasurementNoise::Blocks(b) => {
            out.insert("measurement_noise".into(), per_step_json(b));
        }
        MeasurementNoise::Dense(_) => {
            return Err(FormatError::new(
                "measurement_noise",
                "a dense Σ_v has no structured form: write the reference form (sigmaV) instead",
            ));
        }
    }
    let prior = match &problem.prior {
        Prior::RandomWalk {
            mean,
            initial_cov,
            step_cov,
        } => {
            let mut p = Map::new();
            p.insert("kind".into(), json!("random_walk"));
            p.insert("mean".into(), mat_to_json(mean));
            p.insert("initial_cov".into(), mat_to_json(initial_cov));
            if !empty(step_cov) {
                p.insert("step_cov".into(), per_step_json(step_cov));
            }
            Value::Object(p)
        }
        Prior::Dense { mean, cov } => {
            let n_theta = problem.n_theta();
            let m = Mat::from_fn(n_t, n_theta, |k, i| mean[k * n_theta + i]);
            json!({ "kind": "dense", "mean": mat_to_json(&m), "cov": mat_to_json(cov) })
        }
    };
    out.insert("prior".into(), prior);
    out.insert("estimate_bias".into(), json!(problem.estimate_bias));
    let mut sdp = Map::new();
    sdp.insert("desired_snr".into(), num(problem.sdp_scaling.desired_snr));
    if let Some(m) = &problem.sdp_scaling.matrix_scale {
        sdp.insert("matrix_scale".into(), mat_to_json(m));
    }
    out.insert("sdp".into(), Value::Object(sdp));
    Ok(Value::Object(out))
}

/// A problem in the reference form (dense `sigmaX`, `sigmaV`, `sigmaC`, as the MATLAB reference
/// takes them). Reading it back recognises the structure again (to within [`STRUCTURE_TOL`]).
pub fn problem_to_reference_json(problem: &Problem) -> Value {
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let n_theta = n_y * n_x;
    let flat = |m: &Mat<f64>| -> Value {
        let mut v = Vec::with_capacity(m.nrows() * m.ncols());
        for k in 0..m.nrows() {
            for j in 0..m.ncols() {
                let x = m[(k, j)];
                v.push(if x.is_finite() { num(x) } else { Value::Null });
            }
        }
        Value::Array(v)
    };
    let (mean, sigma_c) = dense_prior(&problem.prior, n_t, n_theta);
    json!({
        "sigmaV": mat_to_json(&dense_measurement_noise(&problem.measurement_noise, n_t, n_y)),
        "sigmaX": mat_to_json(&dense_state_covariance(&problem.state_covariance, n_t, n_x)),
        "sigmaC": mat_to_json(&sigma_c),
        "nominalX": flat(&problem.nominal_state),
        "measuredY": flat(&problem.measurements),
        "nominalVecC": mean.iter().map(|&x| num(x)).collect::<Vec<_>>(),
        "sizeCk": [n_y, n_x],
        "estimateBias": problem.estimate_bias,
        "desiredSnr": num(problem.sdp_scaling.desired_snr),
        "matrixScale": problem.sdp_scaling.matrix_scale.as_ref().map_or(json!(1.0), mat_to_json),
    })
}
