//! Job requests (decoding and validation of the execute body) and job execution (building the
//! problem, running the method, making the result document). Transport-free and synchronous:
//! the worker runs [`execute`] on the blocking pool.

use std::time::Instant;

use estimator::baselines::BaselineError;
use estimator::baselines::sonar_slam::{Navigation, SonarSlamSettings};
use estimator::format::{NavigationPair, mat_to_json, parse_problem};
use estimator::problem::{MeasurementNoise, PerStep, Prior, Problem, SdpScaling, StateCovariance};
use estimator::{CancelToken, Control, Estimate, EstimatorError, ProgressEvent, SolveSettings};
use faer::Mat;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::error::{ApiError, decode_json, join_path};
use crate::model::{JobErrorInfo, PROCESSES};
use crate::profile::{Reconstruction, SeabedProfile, SoundingSet, seabed_profile};
use crate::runs::Run;
use crate::runs::problem::{BuiltProblem, ProblemSpec, build_problem};

/// Horizon handling of an execute request.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(tag = "mode", rename_all = "snake_case", deny_unknown_fields)]
pub enum Horizon {
    /// Solve only the first `max_steps` steps.
    Truncate { max_steps: usize },
    /// Solve consecutive windows of `window` steps, each its own problem (the window's prior and
    /// state covariance are the marginals at its first step); results per window.
    Windows { window: usize },
}

/// A seabed grid request.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GridRequest {
    /// Cell size, m.
    pub cell_size: f64,
    /// `[xmin, xmax, ymin, ymax]`, m; default the soundings' bounding box padded by one cell.
    #[serde(default)]
    pub extent: Option<[f64; 4]>,
    /// Which soundings to grid: `all` (default: the depth beam's SDP-GD reconstruction and every
    /// other beam's measured range, each at its seabed footprint), `estimated` (the depth beam's
    /// reconstruction only), `measured` (every beam's measured range), `vertical` (the depth
    /// beam's reconstruction straight under the vehicle, the thesis' profile; the only set for a
    /// run without attitude). [`crate::profile::SoundingSet`].
    /// Absent: `all` when the run's attitude and beam directions place footprints, else
    /// `vertical`; the grid's `soundings` member says which was gridded.
    #[serde(default)]
    pub soundings: Option<crate::profile::SoundingSet>,
}

impl GridRequest {
    /// As the gridder's spec (Gaussian width one cell, search radius three cells).
    pub fn spec(&self) -> estimator::grid::GridSpec {
        estimator::grid::GridSpec { cell_size: self.cell_size, extent: self.extent, gaussian_width: None, search_radius: None }
    }
}

/// What the job reads.
#[derive(Clone, Debug, PartialEq)]
pub enum JobInputs {
    /// An inline problem file (`estimator::format`, structured or reference form).
    Inline { problem: Value },
    /// A run (and, for sonar-slam, a map run) with the problem builder's options.
    Run { run: String, map_run: Option<String>, spec: ProblemSpec },
    /// A survey's runs (process `survey-grid`, [`crate::survey`]).
    Survey(crate::survey::SurveyInputs),
}

impl JobInputs {
    /// The problem builder's options, for run and survey inputs.
    pub fn spec(&self) -> Option<&ProblemSpec> {
        match self {
            JobInputs::Inline { .. } => None,
            JobInputs::Run { spec, .. } | JobInputs::Survey(crate::survey::SurveyInputs { spec, .. }) => Some(spec),
        }
    }
}

/// A decoded, validated execute request.
#[derive(Clone, Debug)]
pub struct ExecuteRequest {
    pub process_id: String,
    pub inputs: JobInputs,
    pub settings: SolveSettings,
    pub compare: Vec<String>,
    pub horizon: Option<Horizon>,
    pub grid: Option<GridRequest>,
    /// Settings of the sonar-SLAM processes (`baseline`; for an inline problem its
    /// `navigation.settings` are used instead). `prefilter` is set by the process id.
    pub baseline: SonarSlamSettings,
}

/// Whether a process is one of the sonar-SLAM baselines (they read navigation data, not θ).
pub fn is_sonar_slam(process_id: &str) -> bool {
    matches!(process_id, "sonar-slam" | "sonar-slam-prefiltered")
}

impl ExecuteRequest {
    /// Run ids the request reads.
    pub fn run_ids(&self) -> Vec<String> {
        match &self.inputs {
            JobInputs::Inline { .. } => vec![],
            JobInputs::Survey(s) => s.runs.clone(),
            JobInputs::Run { run, map_run, .. } => {
                let mut v = vec![run.clone()];
                if let Some(m) = map_run {
                    if m != run {
                        v.push(m.clone());
                    }
                }
                v
            }
        }
    }
}

fn expect_object<'a>(v: &'a Value, field: &str) -> Result<&'a serde_json::Map<String, Value>, ApiError> {
    v.as_object().ok_or_else(|| ApiError::invalid(field, format!("must be a JSON object, found {}", kind_of(v))))
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn check_keys(map: &serde_json::Map<String, Value>, allowed: &[&str], prefix: &str) -> Result<(), ApiError> {
    for k in map.keys() {
        if !allowed.contains(&k.as_str()) {
            return Err(ApiError::invalid(join_path(prefix, k), format!("unknown field; expected one of {}", allowed.join(", "))));
        }
    }
    Ok(())
}

/// Check a process id.
pub fn check_process(process_id: &str) -> Result<(), ApiError> {
    if PROCESSES.contains(&process_id) {
        Ok(())
    } else {
        Err(ApiError::NotFound { what: "process", id: process_id.to_string() })
    }
}

/// Decode and validate an execute request body (everything except the inline problem's
/// contents, which [`check_inline_problem`] parses, and the existence of runs). The members are
/// checked in this order, so the first error of a body with several is always the same one.
pub fn decode_execute(process_id: &str, body: &Value) -> Result<ExecuteRequest, ApiError> {
    check_process(process_id)?;
    let map = expect_object(body, "")
        .map_err(|_| ApiError::invalid("", format!("the execute request must be a JSON object, found {}", kind_of(body))))?;
    // `response` and `outputs` are the OGC execute members (checked by `ogc::execute_members`).
    check_keys(map, &["inputs", "settings", "compare", "horizon", "grid", "baseline", "response", "outputs"], "")?;
    let inputs = decode_inputs(process_id, map)?;
    let settings = decode_settings(map)?;
    let compare = decode_compare(process_id, map)?;
    let horizon = decode_horizon(map, &inputs)?;
    let grid = decode_grid(process_id, map, &inputs)?;
    let baseline = decode_baseline(map)?;
    check_navigation(process_id, &compare, &inputs)?;
    Ok(ExecuteRequest { process_id: process_id.to_string(), inputs, settings, compare, horizon, grid, baseline })
}

type JsonMap = serde_json::Map<String, Value>;

/// An optional member that must be an object when present, decoded (absent or null: the default).
fn optional_object<T: serde::de::DeserializeOwned + Default>(v: Option<&Value>, field: &str) -> Result<T, ApiError> {
    match v {
        None | Some(Value::Null) => Ok(T::default()),
        Some(v) => {
            expect_object(v, field)?;
            decode_json(v.clone(), field)
        }
    }
}

/// `inputs`: a survey's runs (process `survey-grid`), a run with the builder's options, or an
/// inline problem.
fn decode_inputs(process_id: &str, map: &JsonMap) -> Result<JobInputs, ApiError> {
    let inputs_v = map.get("inputs").ok_or_else(|| ApiError::invalid("inputs", "required"))?;
    let inputs_m = expect_object(inputs_v, "inputs")?;
    if process_id == crate::survey::PROCESS {
        Ok(JobInputs::Survey(crate::survey::decode_inputs(inputs_m)?))
    } else if inputs_m.contains_key("run") {
        decode_run_inputs(inputs_m)
    } else {
        decode_inline_inputs(inputs_m)
    }
}

/// `inputs` of a run job: `run`, optional `map_run` and `problem` (the builder's options).
fn decode_run_inputs(inputs_m: &JsonMap) -> Result<JobInputs, ApiError> {
    check_keys(inputs_m, &["run", "map_run", "problem"], "inputs")?;
    let run = id_string(&inputs_m["run"], "inputs.run")?;
    let map_run = match inputs_m.get("map_run") {
        None | Some(Value::Null) => None,
        Some(v) => Some(id_string(v, "inputs.map_run")?),
    };
    let spec: ProblemSpec = optional_object(inputs_m.get("problem"), "inputs.problem")?;
    if spec.rate_hz.is_some_and(|r| !(r.is_finite() && r > 0.0)) {
        return Err(ApiError::invalid("inputs.problem.rate_hz", "must be a positive finite rate in Hz (or absent: the samples as recorded)"));
    }
    Ok(JobInputs::Run { run, map_run, spec })
}

/// `inputs` of an inline problem: `problem` (parsed later, [`check_inline_problem`]).
fn decode_inline_inputs(inputs_m: &JsonMap) -> Result<JobInputs, ApiError> {
    check_keys(inputs_m, &["problem"], "inputs")?;
    let problem = inputs_m.get("problem").ok_or_else(|| ApiError::invalid("inputs", "needs `problem` (an inline problem) or `run` (a run id)"))?;
    expect_object(problem, "inputs.problem")?;
    Ok(JobInputs::Inline { problem: problem.clone() })
}

/// `settings`, decoded and validated.
fn decode_settings(map: &JsonMap) -> Result<SolveSettings, ApiError> {
    let settings: SolveSettings = optional_object(map.get("settings"), "settings")?;
    settings.validate().map_err(|e| ApiError::invalid(join_path("settings", &e.field), e.reason))?;
    Ok(settings)
}

/// `compare`: known processes, none a survey grid, none twice or the job's own.
fn decode_compare(process_id: &str, map: &JsonMap) -> Result<Vec<String>, ApiError> {
    let compare: Vec<String> = match map.get("compare") {
        None | Some(Value::Null) => vec![],
        Some(v) => decode_json(v.clone(), "compare")?,
    };
    for (i, c) in compare.iter().enumerate() {
        if !PROCESSES.contains(&c.as_str()) {
            return Err(ApiError::invalid(format!("compare[{i}]"), format!("unknown process `{c}`; expected one of {}", PROCESSES.join(", "))));
        }
        if c == crate::survey::PROCESS || process_id == crate::survey::PROCESS {
            return Err(ApiError::invalid(format!("compare[{i}]"), "a survey grid is not compared with other methods, nor compares them"));
        }
        if c == process_id || compare[..i].contains(c) {
            return Err(ApiError::invalid(format!("compare[{i}]"), format!("`{c}` is already computed by this job")));
        }
    }
    Ok(compare)
}

/// `horizon`: at least one step or window, and no windows of the two-stage variant.
fn decode_horizon(map: &JsonMap, inputs: &JobInputs) -> Result<Option<Horizon>, ApiError> {
    let horizon: Option<Horizon> = match map.get("horizon") {
        None | Some(Value::Null) => None,
        Some(v) => Some(decode_json(v.clone(), "horizon")?),
    };
    match &horizon {
        Some(Horizon::Truncate { max_steps: 0 }) => return Err(ApiError::invalid("horizon.max_steps", "must be at least 1")),
        Some(Horizon::Windows { window: 0 }) => return Err(ApiError::invalid("horizon.window", "must be at least 1")),
        _ => {}
    }
    if let (Some(Horizon::Windows { .. }), Some(spec)) = (&horizon, inputs.spec()) {
        if spec.variant == crate::runs::problem::Variant::TwoStage {
            return Err(ApiError::unprocessable(
                "horizon",
                "windows are not combined with `inputs.problem.variant` = \"two_stage\" (its depth stage needs the whole first stage): use `truncate` or the direct variant",
            ));
        }
    }
    Ok(horizon)
}

/// `grid` (required by a survey), checked by [`check_grid`].
fn decode_grid(process_id: &str, map: &JsonMap, inputs: &JobInputs) -> Result<Option<GridRequest>, ApiError> {
    let grid: Option<GridRequest> = match map.get("grid") {
        None | Some(Value::Null) => None,
        Some(v) => Some(decode_json(v.clone(), "grid")?),
    };
    if grid.is_none() && process_id == crate::survey::PROCESS {
        return Err(ApiError::invalid("grid", "required: the survey's grid (`cell_size`, optional `extent`, `soundings`)"));
    }
    if let Some(g) = &grid {
        check_grid(g, process_id, inputs)?;
    }
    Ok(grid)
}

/// A grid request's cell size and extent (at most [`estimator::grid::MAX_CELLS`] cells), and
/// that the job makes a seabed profile to grid: an sdpgd or survey job over runs with the depth row.
fn check_grid(g: &GridRequest, process_id: &str, inputs: &JobInputs) -> Result<(), ApiError> {
    if !(g.cell_size.is_finite() && g.cell_size > 0.0) {
        return Err(ApiError::invalid("grid.cell_size", "must be a positive finite size in m"));
    }
    if let Some([x0, x1, y0, y1]) = g.extent {
        if !([x0, x1, y0, y1].iter().all(|v| v.is_finite()) && x0 < x1 && y0 < y1) {
            return Err(ApiError::invalid("grid.extent", "must be [xmin, xmax, ymin, ymax] with xmin < xmax and ymin < ymax"));
        }
        let cells = ((x1 - x0) / g.cell_size).ceil() * ((y1 - y0) / g.cell_size).ceil();
        if !(cells <= estimator::grid::MAX_CELLS as f64) {
            return Err(ApiError::invalid("grid.cell_size", format!("the extent at this cell size is {cells} cells, more than {}", estimator::grid::MAX_CELLS)));
        }
    }
    match inputs {
        JobInputs::Inline { .. } => {
            return Err(ApiError::unprocessable(
                "grid",
                "the seabed grid needs positions: give a run job (`inputs.run`) whose problem has the depth row; an inline problem has none",
            ));
        }
        JobInputs::Run { spec, .. } | JobInputs::Survey(crate::survey::SurveyInputs { spec, .. }) => {
            if !spec.rows.contains(&crate::runs::problem::OutputRow::Depth) {
                return Err(ApiError::unprocessable("grid", "the seabed grid needs the depth row in `inputs.problem.rows`"));
            }
        }
    }
    if process_id != "sdpgd" && process_id != crate::survey::PROCESS {
        return Err(ApiError::unprocessable("grid", "the seabed grid is made from the sdpgd reconstruction: use process `sdpgd`"));
    }
    Ok(())
}

/// `baseline`: the sonar-SLAM settings (the pre-filter is the process's), validated.
fn decode_baseline(map: &JsonMap) -> Result<SonarSlamSettings, ApiError> {
    let baseline: SonarSlamSettings = match map.get("baseline") {
        None | Some(Value::Null) => SonarSlamSettings::default(),
        Some(v) => {
            let m = expect_object(v, "baseline")?;
            if m.contains_key("prefilter") {
                return Err(ApiError::invalid(
                    "baseline.prefilter",
                    "the pre-filter is chosen by the process: `sonar-slam` (raw map) or `sonar-slam-prefiltered` (Butterworth-filtered map)",
                ));
            }
            decode_json(v.clone(), "baseline")?
        }
    };
    baseline.validate().map_err(|e| ApiError::invalid(join_path("baseline", e.field()), baseline_reason(&e)))?;
    Ok(baseline)
}

/// A sonar-SLAM baseline (the process or one compared) needs navigation data: a test run and a
/// map run, or an inline problem with a `navigation` block.
fn check_navigation(process_id: &str, compare: &[String], inputs: &JobInputs) -> Result<(), ApiError> {
    let sonar: Vec<&str> = std::iter::once(process_id).chain(compare.iter().map(String::as_str)).filter(|p| is_sonar_slam(p)).collect();
    if let Some(p) = sonar.first() {
        match inputs {
            JobInputs::Inline { problem } if problem.get("navigation").is_none_or(Value::is_null) => {
                return Err(ApiError::unprocessable(
                    "inputs.run",
                    format!(
                        "{p} needs navigation data: give `inputs.run` (the test run) and `inputs.map_run` (the run that made the map), or an inline problem with a `navigation` block"
                    ),
                ));
            }
            JobInputs::Run { map_run: None, .. } => {
                return Err(ApiError::invalid("inputs.map_run", format!("{p} needs the id of the run that makes the map")));
            }
            _ => {}
        }
    }
    Ok(())
}

/// A baseline error's reason (its field is reported separately).
fn baseline_reason(e: &BaselineError) -> String {
    match e {
        BaselineError::Setting { reason, .. } | BaselineError::Input { reason, .. } | BaselineError::Numerical { reason, .. } => reason.clone(),
    }
}

fn id_string(v: &Value, field: &str) -> Result<String, ApiError> {
    match v.as_str() {
        Some(s) if !s.is_empty() && s.len() <= 64 && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') => Ok(s.to_string()),
        Some(_) => Err(ApiError::invalid(field, "must be a run id (letters, digits, `-`, `_`; at most 64)")),
        None => Err(ApiError::invalid(field, format!("must be a string (a run id), found {}", kind_of(v)))),
    }
}

/// Parse an inline problem (so bad problems are refused at submission with their JSON path).
/// May take a while for big problems: call it off the async runtime.
pub fn check_inline_problem(problem: &Value) -> Result<(), ApiError> {
    guarded(|| parse_problem(problem))
        .map_err(|m| ApiError::Internal(format!("problem parser failed: {m}")))?
        .map_err(|e| ApiError::invalid(join_path("inputs.problem", e.path.trim_start_matches('$').trim_start_matches('.')), e.reason))?;
    Ok(())
}

/// Run `f`, turning a panic into an error message (a bug must fail the job, not the worker).
pub fn guarded<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|p| {
        p.downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| p.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "panic".into())
    })
}

/// Canonical JSON text (object keys sorted at every level), for the idempotency hash.
pub fn canonical_json(v: &Value) -> String {
    fn canon(v: &Value) -> Value {
        match v {
            Value::Object(m) => {
                let mut keys: Vec<&String> = m.keys().collect();
                keys.sort();
                let mut out = serde_json::Map::new();
                for k in keys {
                    out.insert(k.clone(), canon(&m[k]));
                }
                Value::Object(out)
            }
            Value::Array(a) => Value::Array(a.iter().map(canon).collect()),
            other => other.clone(),
        }
    }
    // serde_json's default map is ordered by key; `canon` makes that explicit either way.
    let c = canon(v);
    let mut out = String::new();
    write_sorted(&c, &mut out);
    out
}

fn write_sorted(v: &Value, out: &mut String) {
    match v {
        Value::Object(m) => {
            let mut keys: Vec<&String> = m.keys().collect();
            keys.sort();
            out.push('{');
            for (i, k) in keys.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&Value::String((*k).clone()).to_string());
                out.push(':');
                write_sorted(&m[*k], out);
            }
            out.push('}');
        }
        Value::Array(a) => {
            out.push('[');
            for (i, x) in a.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_sorted(x, out);
            }
            out.push(']');
        }
        other => out.push_str(&other.to_string()),
    }
}

/// FNV-1a (64 bit) of the canonical request with its length: the idempotency fingerprint.
pub fn request_hash(process_id: &str, body: &Value) -> String {
    let text = format!("{process_id}\n{}", canonical_json(body));
    let mut h: u64 = 0xcbf29ce484222325;
    for b in text.as_bytes() {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    format!("{h:016x}-{}", text.len())
}

// ---------------------------------------------------------------------------------------------
// Problem slicing (horizon handling)

fn sub(m: &Mat<f64>, r0: usize, c0: usize, nr: usize, nc: usize) -> Mat<f64> {
    Mat::from_fn(nr, nc, |i, j| m[(r0 + i, c0 + j)])
}

fn slice_trans(ps: &PerStep<Mat<f64>>, start: usize, len: usize) -> PerStep<Mat<f64>> {
    // Lists indexed k = 0 .. n_T−2: a window of `len` steps needs `len − 1` of them.
    ps.slice(start, len.saturating_sub(1))
}

/// The problem restricted to steps `start .. start + len`.
///
/// Time-indexed data, per-step blocks and dense covariances are restricted to the window. For
/// the propagated state covariance, the window's initial covariance is the marginal covariance
/// of δx_start (Σ_x0 propagated through A_k, plus Σ_w,k); for the random-walk prior, the window's
/// initial covariance is the marginal of θ_start (Σ_θ0 + Σ_{k<start} Σ_η,k). So the window's
/// prior and state model are exactly the marginals of the full problem's on those steps.
pub fn slice_problem(p: &Problem, start: usize, len: usize) -> Problem {
    let (n_x, n_y) = (p.n_x(), p.n_y());
    let n_theta = p.n_theta();
    assert!(len >= 1 && start + len <= p.n_t(), "window {start}+{len} outside the horizon {}", p.n_t());
    let nominal_state = sub(&p.nominal_state, start, 0, len, n_x);
    let measurements = sub(&p.measurements, start, 0, len, n_y);
    let measurement_noise = match &p.measurement_noise {
        MeasurementNoise::Blocks(b) => MeasurementNoise::Blocks(b.slice(start, len)),
        MeasurementNoise::Dense(m) => MeasurementNoise::Dense(sub(m, start * n_y, start * n_y, len * n_y, len * n_y)),
    };
    let state_covariance = match &p.state_covariance {
        StateCovariance::Independent { blocks } => StateCovariance::Independent { blocks: blocks.slice(start, len) },
        StateCovariance::Propagated { transition, initial, process_noise } => {
            let mut cov = initial.clone();
            for k in 0..start {
                let a = transition.at(k);
                let q = process_noise.at(k);
                cov = Mat::from_fn(n_x, n_x, |i, j| {
                    let mut s = q[(i, j)];
                    for l in 0..n_x {
                        for m in 0..n_x {
                            s += a[(i, l)] * cov[(l, m)] * a[(j, m)];
                        }
                    }
                    s
                });
                // Keep it exactly symmetric.
                cov = Mat::from_fn(n_x, n_x, |i, j| 0.5 * (cov[(i, j)] + cov[(j, i)]));
            }
            StateCovariance::Propagated {
                transition: slice_trans(transition, start, len),
                initial: cov,
                process_noise: slice_trans(process_noise, start, len),
            }
        }
        StateCovariance::Dense(m) => StateCovariance::Dense(sub(m, start * n_x, start * n_x, len * n_x, len * n_x)),
    };
    let prior = match &p.prior {
        Prior::RandomWalk { mean, initial_cov, step_cov } => {
            let mut cov = initial_cov.clone();
            for k in 0..start {
                let s = step_cov.at(k);
                cov = Mat::from_fn(n_theta, n_theta, |i, j| cov[(i, j)] + s[(i, j)]);
            }
            Prior::RandomWalk { mean: sub(mean, start, 0, len, n_theta), initial_cov: cov, step_cov: slice_trans(step_cov, start, len) }
        }
        Prior::Dense { mean, cov } => Prior::Dense {
            mean: mean[start * n_theta..(start + len) * n_theta].to_vec(),
            cov: sub(cov, start * n_theta, start * n_theta, len * n_theta, len * n_theta),
        },
    };
    let matrix_scale = p.sdp_scaling.matrix_scale.as_ref().map(|m| sub(m, start * n_y, start * n_y, len * n_y, len * n_y));
    Problem {
        nominal_state,
        measurements,
        measurement_noise,
        state_covariance,
        prior,
        estimate_bias: p.estimate_bias,
        sdp_scaling: SdpScaling { desired_snr: p.sdp_scaling.desired_snr, matrix_scale },
    }
}

// ---------------------------------------------------------------------------------------------
// Execution

/// Why a job failed (stored as the job's error).
#[derive(Clone, Debug, PartialEq)]
pub struct JobFailure {
    pub code: &'static str,
    pub message: String,
}

impl JobFailure {
    pub(crate) fn new(code: &'static str, message: impl Into<String>) -> Self {
        JobFailure { code, message: message.into() }
    }
    /// As the job's error info.
    pub fn info(&self) -> JobErrorInfo {
        JobErrorInfo::new(self.code, self.message.clone())
    }
}

impl From<EstimatorError> for JobFailure {
    fn from(e: EstimatorError) -> Self {
        match &e {
            EstimatorError::Cancelled => JobFailure::new("cancelled", "cancelled while running"),
            EstimatorError::Problem(_) => JobFailure::new("invalid_problem", e.to_string()),
            EstimatorError::Settings(_) => JobFailure::new("invalid_settings", e.to_string()),
            EstimatorError::SdpTooLarge { .. } => JobFailure::new("sdp_too_large", e.to_string()),
            _ => JobFailure::new("solver_error", e.to_string()),
        }
    }
}

/// Callbacks of a running job (called from solver threads).
pub struct JobHooks<'a> {
    /// Progress of a stage.
    pub progress: &'a (dyn Fn(&ProgressEvent) + Sync),
    /// Another event (`row_result`, `profile`, …) with its data.
    pub event: &'a (dyn Fn(&str, Value) + Sync),
    pub cancel: CancelToken,
    pub deadline: Option<Instant>,
}

/// The runs a job reads, loaded by the worker.
#[derive(Default)]
pub struct LoadedRuns {
    pub run: Run,
    pub map_run: Option<Run>,
    /// A survey job's runs and base (then `run` is unused: [`crate::survey::load`]).
    pub survey: Option<crate::survey::SurveyLoaded>,
}

/// Which fast path a problem takes (reported with results and by `estimate`).
pub fn structure_json(s: &estimator::format::Structure) -> Value {
    serde_json::to_value(s).unwrap_or(Value::Null)
}

/// The longest horizon whose per-step arrays (θ, predicted, smoothed, predicted_std) a
/// `row_result` event carries; longer parts send the summary only (`steps`, `arrays_in_results`)
/// and the arrays are in the job's results. An event is stored and fanned out to every watcher,
/// so an hour-long run (24 000 steps, about 4 MB of JSON per row) must not put them there.
pub const ROW_RESULT_MAX_STEPS: usize = 5_000;

/// One row's (or the joint) estimate as a `row_result` event.
pub fn estimate_event(e: &Estimate, window: Option<usize>) -> Value {
    let steps = e.theta.nrows();
    let arrays = steps <= ROW_RESULT_MAX_STEPS;
    json!({
        "rows": e.rows,
        "window": window,
        "steps": steps,
        "arrays_in_results": !arrays,
        "theta": arrays.then(|| mat_to_json(&e.theta)),
        "bias": e.bias,
        "predicted": arrays.then(|| mat_to_json(&e.predicted)),
        "smoothed": arrays.then(|| mat_to_json(&e.smoothed)),
        "predicted_std": if arrays { e.predicted_std.as_ref().map(mat_to_json) } else { None },
        "cost": finite(e.cost),
        "cost_warm_start": finite(e.cost_warm_start),
        "iterations": e.iterations,
        "stop_reason": e.stop_reason,
        "warm_start": e.warm_start,
        "starts": estimator::format::starts_json(&e.starts),
        "evaluator": e.evaluator,
    })
}

/// The `profile` event: the whole seabed profile for up to [`ROW_RESULT_MAX_STEPS`] steps;
/// a longer one sends its summary only (`steps`, `arrays_in_results`, the convention and the
/// position source) and the arrays stay in the results' `profile` — an hour-long run's profile
/// is about 5 MB of JSON, stored as an event and fanned out to every watcher otherwise.
pub fn profile_event(p: &SeabedProfile) -> Value {
    let steps = p.t.len();
    if steps <= ROW_RESULT_MAX_STEPS {
        return serde_json::to_value(p).unwrap_or(Value::Null);
    }
    json!({"steps": steps, "arrays_in_results": true, "convention": p.convention, "position_source": p.position_source})
}

fn finite(x: f64) -> Value {
    if x.is_finite() { json!(x) } else { Value::Null }
}

/// Run the job's method(s) and return the result document.
pub fn execute(req: &ExecuteRequest, runs: Option<&LoadedRuns>, hooks: &JobHooks) -> Result<Value, JobFailure> {
    if let JobInputs::Survey(s) = &req.inputs {
        return crate::survey::execute(req, s, runs.and_then(|r| r.survey.as_ref()), hooks);
    }
    let ctl = Control::new(hooks.progress, hooks.cancel.clone(), hooks.deadline);
    // The problem (and what we know about it).
    let mut navigation: Option<NavigationPair> = None;
    let (problem, structure, warnings, built): (Problem, Value, Vec<String>, Option<BuiltProblem>) = match &req.inputs {
        JobInputs::Inline { problem } => {
            let parsed = guarded(|| parse_problem(problem))
                .map_err(|m| JobFailure::new("internal", format!("problem parser failed: {m}")))?
                .map_err(|e| JobFailure::new("invalid_problem", format!("inputs.problem{}: {}", e.path.trim_start_matches('$'), e.reason)))?;
            let s = structure_json(&parsed.structure);
            navigation = parsed.navigation;
            (parsed.problem, s, parsed.warnings, None)
        }
        JobInputs::Run { spec, .. } => {
            let runs = runs.ok_or_else(|| JobFailure::new("internal", "the job's runs were not loaded"))?;
            let built = build_run(&runs.run, spec)?;
            (built.problem.clone(), json!({"form": "run"}), vec![built.noise_note.clone()], Some(built))
        }
        JobInputs::Survey(_) => return Err(JobFailure::new("internal", "a survey job is run by crate::survey")),
    };
    let problem = match &req.horizon {
        Some(Horizon::Truncate { max_steps }) if *max_steps < problem.n_t() => slice_problem(&problem, 0, *max_steps),
        _ => problem,
    };
    let per_window = if req.settings.rows == estimator::RowMode::Joint || problem.n_y() == 1 { 1 } else { problem.n_y() };
    let windows = match &req.horizon {
        Some(Horizon::Windows { window }) => problem.n_t().div_ceil(*window),
        _ => 1,
    };
    let depth_stage_parts = usize::from(two_stage(req));
    (hooks.event)("_plan", json!({"parts": if req.process_id == "sdpgd" { per_window * windows + depth_stage_parts } else { 0 }}));
    let mut methods = vec![req.process_id.clone()];
    methods.extend(req.compare.iter().cloned());
    let mut results = serde_json::Map::new();
    let mut profile: Option<SeabedProfile> = None;
    let input = MethodInput { problem: &problem, structure: &structure, warnings: &warnings, built: built.as_ref(), navigation: navigation.as_ref(), runs, req, ctl: &ctl, hooks };
    for m in &methods {
        if hooks.cancel.is_cancelled() {
            return Err(JobFailure::new("cancelled", "cancelled while running"));
        }
        let slot = if *m == req.process_id { Some(&mut profile) } else { None };
        let r = run_method(m, &input, slot)?;
        results.insert(m.clone(), r);
    }
    // The seabed grid from the profile's soundings (the whole grid in one `grid` event).
    let mut grid_doc: Option<(Value, Option<String>)> = None;
    if let Some(g) = &req.grid {
        grid_doc = Some(match &profile {
            None => (Value::Null, Some("no seabed profile: the problem has no depth row".to_string())),
            Some(p) => match guarded(|| grid_soundings(p, built.as_ref(), runs, g)).map_err(|m| JobFailure::new("internal", format!("gridding panicked: {m}")))? {
                Ok((grid, set)) => {
                    let mut v = serde_json::to_value(&grid).unwrap_or(Value::Null);
                    // Which soundings, and where the grid lies (for the exports,
                    // `crate::export`): the run's frame and geodetic origin.
                    if let Value::Object(o) = &mut v {
                        o.insert("soundings".into(), serde_json::to_value(set).unwrap_or(Value::Null));
                        if let Some(r) = runs {
                            o.insert("frame".into(), serde_json::to_value(r.run.frame).unwrap_or(Value::Null));
                            o.insert("origin".into(), serde_json::to_value(r.run.origin).unwrap_or(Value::Null));
                        }
                    }
                    (hooks.event)("grid", v.clone());
                    (v, None)
                }
                Err(e) => (Value::Null, Some(e.to_string())),
            },
        });
    }
    let mut doc = results.remove(&req.process_id).unwrap_or(Value::Null);
    if let Value::Object(o) = &mut doc {
        o.insert("method".into(), json!(req.process_id));
        if !results.is_empty() {
            o.insert("compare".into(), Value::Object(results));
        }
        if let Some(b) = &built {
            o.insert("times".into(), json!(b.times));
            o.insert("row_names".into(), json!(b.row_names));
            o.insert("depth_offset".into(), json!(b.depth_offset));
            o.insert("built".into(), serde_json::to_value(b.summary()).unwrap_or(Value::Null));
        }
        if let Some(p) = &profile {
            o.insert("profile".into(), serde_json::to_value(p).unwrap_or(Value::Null));
        }
        if let Some((g, err)) = grid_doc {
            o.insert("grid".into(), g);
            if let Some(e) = err {
                o.insert("grid_error".into(), json!(e));
            }
        }
    }
    Ok(doc)
}

/// A run's problem, built (a failure is the job's `invalid_run`).
fn build_run(run: &Run, spec: &ProblemSpec) -> Result<BuiltProblem, JobFailure> {
    guarded(|| build_problem(run, spec))
        .map_err(|m| JobFailure::new("internal", format!("problem builder failed: {m}")))?
        .map_err(|e| JobFailure::new("invalid_run", format!("{}: {}", e.field, e.reason)))
}

/// One run's soundings as a `sdpgd` run job with `grid` `g` grids them (the survey grid's
/// per-run step, [`crate::survey`]): the run's problem built, the sdpgd reconstruction solved
/// with `req`'s settings and horizon (its events through `hooks`), its profile's soundings of
/// `g.soundings`, and the set gridded.
pub fn run_soundings(req: &ExecuteRequest, runs: &LoadedRuns, g: &GridRequest, hooks: &JobHooks) -> Result<(Vec<estimator::grid::Sounding>, SoundingSet), JobFailure> {
    let JobInputs::Run { spec, .. } = &req.inputs else { return Err(JobFailure::new("internal", "run_soundings needs run inputs")) };
    let built = build_run(&runs.run, spec)?;
    let problem = match &req.horizon {
        Some(Horizon::Truncate { max_steps }) if *max_steps < built.problem.n_t() => slice_problem(&built.problem, 0, *max_steps),
        _ => built.problem.clone(),
    };
    let ctl = Control::new(hooks.progress, hooks.cancel.clone(), hooks.deadline);
    let mut profile = None;
    let warnings = [built.noise_note.clone()];
    let structure = json!({"form": "run"});
    let input = MethodInput { problem: &problem, structure: &structure, warnings: &warnings, built: Some(&built), navigation: None, runs: Some(runs), req, ctl: &ctl, hooks };
    run_method("sdpgd", &input, Some(&mut profile))?;
    let p = profile.ok_or_else(|| JobFailure::new("invalid_run", "no seabed profile: the problem has no depth row"))?;
    guarded(|| soundings_of(&p, Some(&built), Some(runs), g))
        .map_err(|m| JobFailure::new("internal", format!("soundings panicked: {m}")))?
        .map_err(|e| JobFailure::new("invalid_request", e))
}

/// The grid of a profile's soundings as `g` asks ([`soundings_of`]), and the set gridded.
fn grid_soundings(
    p: &SeabedProfile,
    built: Option<&BuiltProblem>,
    runs: Option<&LoadedRuns>,
    g: &GridRequest,
) -> Result<(estimator::grid::SeabedGrid, SoundingSet), String> {
    let (soundings, set) = soundings_of(p, built, runs, g)?;
    Ok((estimator::grid::grid(&soundings, &g.spec()).map_err(|e| e.to_string())?, set))
}

/// A profile's soundings as `g` asks (`soundings`: which beams, where), and the set: without
/// `soundings`, every beam when their footprints can be placed, else the vertical profile.
fn soundings_of(
    p: &SeabedProfile,
    built: Option<&BuiltProblem>,
    runs: Option<&LoadedRuns>,
    g: &GridRequest,
) -> Result<(Vec<estimator::grid::Sounding>, SoundingSet), String> {
    let (soundings, set) = match (built, runs, g.soundings) {
        (Some(b), Some(r), Some(set)) => (p.beam_soundings(b, &r.run, set)?, set),
        (Some(b), Some(r), None) => match p.beam_soundings(b, &r.run, SoundingSet::All) {
            Ok(s) if s.iter().any(|s| s.z.is_finite()) => (s, SoundingSet::All),
            _ => (p.soundings(), SoundingSet::Vertical),
        },
        _ => (p.soundings(), SoundingSet::Vertical),
    };
    Ok((soundings, set))
}

/// What a method runs on: the job's problem and what is known about it, the request, the
/// solver's control and the job's hooks.
struct MethodInput<'a> {
    problem: &'a Problem,
    /// The problem's `structure` member (an inline problem's fast paths, a run's `{"form": "run"}`).
    structure: &'a Value,
    warnings: &'a [String],
    built: Option<&'a BuiltProblem>,
    navigation: Option<&'a NavigationPair>,
    runs: Option<&'a LoadedRuns>,
    req: &'a ExecuteRequest,
    ctl: &'a Control<'a>,
    hooks: &'a JobHooks<'a>,
}

/// Run one method on the job's problem and return its result document. The job's own method
/// (`profile_slot` given) keeps the seabed profile of an sdpgd reconstruction.
fn run_method(method: &str, m: &MethodInput, profile_slot: Option<&mut Option<SeabedProfile>>) -> Result<Value, JobFailure> {
    match method {
        "sdpgd" => run_sdpgd(m, profile_slot),
        "smoother" => run_smoother(m),
        "smoothing-spline" => run_smoothing_spline(m),
        "sonar-slam" | "sonar-slam-prefiltered" => run_sonar_slam(method, m),
        other => Err(JobFailure::new("unsupported", format!("unknown method `{other}`"))),
    }
}

/// The seabed profile of an sdpgd reconstruction over a run with the depth row (`built`: the
/// job's problem, or the two-stage variant's rows): computed, sent as the `profile` event and
/// kept in `slot` for the results and the grid.
fn keep_profile(built: Option<&BuiltProblem>, slot: Option<&mut Option<SeabedProfile>>, hooks: &JobHooks, rec: Reconstruction) {
    if let (Some(b), Some(slot)) = (built, slot) {
        if let Some(p) = seabed_profile(b, &rec) {
            (hooks.event)("profile", profile_event(&p));
            *slot = Some(p);
        }
    }
}

/// The sdpgd reconstruction: in windows (`horizon.windows` shorter than the horizon) or whole.
fn run_sdpgd(m: &MethodInput, profile_slot: Option<&mut Option<SeabedProfile>>) -> Result<Value, JobFailure> {
    let st: estimator::format::Structure = serde_json::from_value(m.structure.clone()).unwrap_or(estimator::format::Structure {
        form: "run".into(),
        state_covariance: String::new(),
        measurement_noise: String::new(),
        prior: String::new(),
    });
    match &m.req.horizon {
        Some(Horizon::Windows { window }) if *window < m.problem.n_t() => {
            let (doc, stitched) = sdpgd_in_windows(m, *window, &st)?;
            keep_profile(m.built, profile_slot, m.hooks, stitched.reconstruction());
            Ok(doc)
        }
        _ => sdpgd_whole(m, &st, profile_slot),
    }
}

/// The windows' reconstructions on the whole horizon (the std only when every window has it).
struct Stitched {
    /// predicted, smoothed, predicted_std, smoothed_std (n_T × n_y; NaN where a window had none).
    parts: [Mat<f64>; 4],
    has_predicted_std: bool,
    has_smoothed_std: bool,
}

impl Stitched {
    fn new(n_t: usize, n_y: usize) -> Self {
        let nan = || Mat::<f64>::from_fn(n_t, n_y, |_, _| f64::NAN);
        Stitched { parts: [nan(), nan(), nan(), nan()], has_predicted_std: true, has_smoothed_std: true }
    }

    /// Window `sol`'s rows at steps `start .. start + len`.
    fn add(&mut self, sol: &estimator::Solution, start: usize, len: usize) {
        self.has_predicted_std &= sol.predicted_std.is_some();
        self.has_smoothed_std &= sol.smoothed_std.is_some();
        let n_y = self.parts[0].ncols();
        for (dst, src) in self.parts.iter_mut().zip([Some(&sol.predicted), Some(&sol.smoothed), sol.predicted_std.as_ref(), sol.smoothed_std.as_ref()]) {
            if let Some(src) = src {
                for k in 0..len.min(src.nrows()) {
                    for i in 0..n_y.min(src.ncols()) {
                        dst[(start + k, i)] = src[(k, i)];
                    }
                }
            }
        }
    }

    fn reconstruction(&self) -> Reconstruction<'_> {
        Reconstruction {
            predicted: &self.parts[0],
            smoothed: &self.parts[1],
            predicted_std: self.has_predicted_std.then_some(&self.parts[2]),
            smoothed_std: self.has_smoothed_std.then_some(&self.parts[3]),
        }
    }
}

/// sdpgd on consecutive windows of `window` steps, each its own problem ([`slice_problem`]):
/// the document (`windows`, each with its `start_step` and `steps`) and the stitched reconstruction.
fn sdpgd_in_windows(m: &MethodInput, window: usize, st: &estimator::format::Structure) -> Result<(Value, Stitched), JobFailure> {
    let (problem, n_t) = (m.problem, m.problem.n_t());
    let mut out = Vec::new();
    let mut stitched = Stitched::new(n_t, problem.n_y());
    let (mut start, mut w) = (0, 0);
    while start < n_t {
        let len = window.min(n_t - start);
        let sub = slice_problem(problem, start, len);
        let on_part = |e: &Estimate| (m.hooks.event)("row_result", estimate_event(e, Some(w)));
        let sol = guarded(|| estimator::solve(&sub, &m.req.settings, m.ctl, &on_part))
            .map_err(|msg| JobFailure::new("internal", format!("solver panicked: {msg}")))??;
        stitched.add(&sol, start, len);
        let mut j = estimator::format::solution_to_json(&sol, &sub, st, m.warnings);
        if let Value::Object(o) = &mut j {
            o.insert("start_step".into(), json!(start));
            o.insert("steps".into(), json!(len));
        }
        out.push(j);
        start += len;
        w += 1;
    }
    Ok((json!({"structure": m.structure, "windows": out, "window": window, "n_t": n_t}), stitched))
}

/// sdpgd on the whole horizon, then the two-stage variant's depth stage ([`solve_depth_stage`]);
/// the profile of the whole reconstruction is kept.
fn sdpgd_whole(m: &MethodInput, st: &estimator::format::Structure, profile_slot: Option<&mut Option<SeabedProfile>>) -> Result<Value, JobFailure> {
    let on_part = |e: &Estimate| (m.hooks.event)("row_result", estimate_event(e, None));
    let sol = guarded(|| estimator::solve(m.problem, &m.req.settings, m.ctl, &on_part))
        .map_err(|msg| JobFailure::new("internal", format!("solver panicked: {msg}")))??;
    let mut j = estimator::format::solution_to_json(&sol, m.problem, st, m.warnings);
    if let Value::Object(o) = &mut j {
        o.insert("structure".into(), m.structure.clone());
    }
    match (m.built, two_stage(m.req)) {
        (Some(b), true) => {
            let (depth_doc, combined) = solve_depth_stage(b, m.problem, &sol, m.req, m.ctl, m.hooks)?;
            if let Value::Object(o) = &mut j {
                o.insert("depth_stage".into(), depth_doc);
            }
            let all_rows = BuiltProblem { rows: combined.rows.clone(), ..b.clone() };
            keep_profile(Some(&all_rows), profile_slot, m.hooks, combined.reconstruction());
        }
        _ => keep_profile(m.built, profile_slot, m.hooks, Reconstruction {
            predicted: &sol.predicted,
            smoothed: &sol.smoothed,
            predicted_std: sol.predicted_std.as_ref(),
            smoothed_std: sol.smoothed_std.as_ref(),
        }),
    }
    Ok(j)
}

/// The `smoother` process: the dual Kalman smoother.
fn run_smoother(m: &MethodInput) -> Result<Value, JobFailure> {
    let t0 = Instant::now();
    let z = guarded(|| estimator::smoother::dual_kalman_smoother(m.problem, m.ctl))
        .map_err(|msg| JobFailure::new("internal", format!("smoother panicked: {msg}")))??;
    smoother_json(m.problem, &z, t0.elapsed().as_secs_f64())
}

/// The `smoothing-spline` process ([`smoothing_spline_json`]) with its run time.
fn run_smoothing_spline(m: &MethodInput) -> Result<Value, JobFailure> {
    let t0 = Instant::now();
    let times = spline_times(m.problem, m.built)?;
    let mut doc = guarded(|| smoothing_spline_json(m.problem, &times, m.built.map(|b| b.row_names.as_slice())))
        .map_err(|msg| JobFailure::new("internal", format!("smoothing spline panicked: {msg}")))??;
    if let Value::Object(o) = &mut doc {
        o.insert("timings".into(), json!({"total": t0.elapsed().as_secs_f64()}));
    }
    Ok(doc)
}

/// A sonar-SLAM baseline (`sonar-slam-prefiltered`: with the pre-filtered map) with its run time.
fn run_sonar_slam(method: &str, m: &MethodInput) -> Result<Value, JobFailure> {
    let prefilter = method == "sonar-slam-prefiltered";
    let (map_nav, test_nav, mut settings) = sonar_slam_inputs(method, m)?;
    settings.prefilter = prefilter;
    let t0 = Instant::now();
    let r = guarded(|| estimator::baselines::sonar_slam::sonar_slam(&map_nav, &test_nav, &settings))
        .map_err(|msg| JobFailure::new("internal", format!("baseline panicked: {msg}")))?
        .map_err(|e| JobFailure::new("baseline_error", e.to_string()))?;
    let mut doc = estimator::format::sonar_slam_to_json(&r, &settings);
    if let Value::Object(o) = &mut doc {
        o.insert("timings".into(), json!({"total": t0.elapsed().as_secs_f64()}));
    }
    Ok(doc)
}

/// A sonar-SLAM baseline's (map run, test run, settings): from the runs (the map run's problem
/// built with the job's options), or from the inline problem's `navigation` block (whose own
/// settings then apply).
fn sonar_slam_inputs(method: &str, m: &MethodInput) -> Result<(Navigation, Navigation, SonarSlamSettings), JobFailure> {
    match (&m.req.inputs, m.navigation) {
        (JobInputs::Inline { .. }, Some(nav)) => Ok((nav.map.clone(), nav.test.clone(), nav.settings.clone())),
        (JobInputs::Run { spec, .. }, _) => {
            let (Some(runs), Some(built)) = (m.runs, m.built) else {
                return Err(JobFailure::new("internal", "the job's runs were not loaded"));
            };
            let map_run = runs.map_run.as_ref().ok_or_else(|| JobFailure::new("unsupported", format!("{method} needs inputs.map_run")))?;
            let map_built = guarded(|| build_problem(map_run, spec))
                .map_err(|msg| JobFailure::new("internal", format!("problem builder failed: {msg}")))?
                .map_err(|e| JobFailure::new("invalid_run", format!("map run: {}: {}", e.field, e.reason)))?;
            Ok((map_built.navigation, built.navigation.clone(), m.req.baseline.clone()))
        }
        (JobInputs::Inline { .. }, None) => Err(JobFailure::new("unsupported", format!("{method} needs runs or an inline problem with a `navigation` block"))),
        (JobInputs::Survey(_), _) => Err(JobFailure::new("unsupported", format!("{method} does not run on a survey"))),
    }
}

/// Whether the request is a run job of the two-stage variant.
fn two_stage(req: &ExecuteRequest) -> bool {
    matches!(&req.inputs, JobInputs::Run { spec, .. } if spec.variant == crate::runs::problem::Variant::TwoStage)
}

/// The first stage's rows with the depth stage's row appended: the two-stage variant's whole
/// reconstruction, for the seabed profile.
struct CombinedStages {
    rows: Vec<crate::runs::problem::OutputRow>,
    predicted: Mat<f64>,
    smoothed: Mat<f64>,
    predicted_std: Option<Mat<f64>>,
    smoothed_std: Option<Mat<f64>>,
}

impl CombinedStages {
    fn reconstruction(&self) -> Reconstruction<'_> {
        Reconstruction {
            predicted: &self.predicted,
            smoothed: &self.smoothed,
            predicted_std: self.predicted_std.as_ref(),
            smoothed_std: self.smoothed_std.as_ref(),
        }
    }
}

/// The two-stage variant's second stage: the depth row on the first stage's reconstructed
/// positions (C_k x̄_k of the position rows, [`BuiltProblem::depth_stage`]), solved with the
/// same settings; returns its result document and the combined reconstruction. The depth
/// stage's part is reported as a `row_result` event with `"stage": "depth"` and, as its row
/// index, the depth row's place after the first stage's rows.
fn solve_depth_stage(
    built: &BuiltProblem,
    stage1: &Problem,
    sol: &estimator::Solution,
    req: &ExecuteRequest,
    ctl: &Control,
    hooks: &JobHooks,
) -> Result<(Value, CombinedStages), JobFailure> {
    let (n_full, n_t, n1) = (built.times.len(), stage1.n_t(), built.rows.len());
    // The first stage may be truncated (`horizon.max_steps`): the depth stage is built on the
    // whole run with the nominal positions past the horizon, then truncated the same way.
    let estimated = Mat::from_fn(n_full, n1, |k, c| {
        if k < n_t && k < sol.predicted.nrows() {
            sol.predicted[(k, c)]
        } else {
            let j = match built.rows[c] {
                crate::runs::problem::OutputRow::X => 0,
                crate::runs::problem::OutputRow::Y => 1,
                crate::runs::problem::OutputRow::Depth => 2,
            };
            built.problem.nominal_state[(k, j)]
        }
    });
    let p2 = guarded(|| built.depth_stage(&estimated))
        .map_err(|m| JobFailure::new("internal", format!("depth stage builder panicked: {m}")))?
        .map_err(|e| JobFailure::new("invalid_run", format!("depth stage: {}: {}", e.field, e.reason)))?;
    let p2 = if n_t < p2.n_t() { slice_problem(&p2, 0, n_t) } else { p2 };
    let on_part = |e: &Estimate| {
        let mut ev = estimate_event(e, None);
        ev["rows"] = json!([n1]);
        ev["stage"] = json!("depth");
        (hooks.event)("row_result", ev)
    };
    let sol2 = guarded(|| estimator::solve(&p2, &req.settings, ctl, &on_part))
        .map_err(|m| JobFailure::new("internal", format!("solver panicked: {m}")))??;
    let st = estimator::format::Structure { form: "run".into(), state_covariance: String::new(), measurement_noise: String::new(), prior: String::new() };
    let doc = estimator::format::solution_to_json(&sol2, &p2, &st, &[]);
    let join = |a: &Mat<f64>, b: &Mat<f64>| Mat::from_fn(n_t, n1 + 1, |k, c| if c < n1 { a[(k, c)] } else { b[(k, 0)] });
    let join_opt = |a: &Option<Mat<f64>>, b: &Option<Mat<f64>>| match (a, b) {
        (Some(a), Some(b)) => Some(join(a, b)),
        _ => None,
    };
    let mut rows = built.rows.clone();
    rows.push(crate::runs::problem::OutputRow::Depth);
    let combined = CombinedStages {
        rows,
        predicted: join(&sol.predicted, &sol2.predicted),
        smoothed: join(&sol.smoothed, &sol2.smoothed),
        predicted_std: join_opt(&sol.predicted_std, &sol2.predicted_std),
        smoothed_std: join_opt(&sol.smoothed_std, &sol2.smoothed_std),
    };
    Ok((doc, combined))
}

/// The sample times the smoothing spline runs on: a run's sample times (s on the run's clock,
/// the horizon's first n_T), or for an inline problem, which has no times, the step index
/// (uniform steps of 1).
fn spline_times(problem: &Problem, built: Option<&BuiltProblem>) -> Result<Vec<f64>, JobFailure> {
    let n_t = problem.n_t();
    match built {
        Some(b) if b.times.len() >= n_t => Ok(b.times[..n_t].to_vec()),
        Some(b) => Err(JobFailure::new("internal", format!("the built problem has {} sample times for {n_t} steps", b.times.len()))),
        None => Ok((0..n_t).map(|k| k as f64).collect()),
    }
}

/// The `smoothing-spline` process: each measurement row smoothed on its own by the cubic
/// smoothing spline, λ chosen by the diffuse marginal likelihood (no truth used), σ floored at
/// the problem builder's σ_v floor. The result document: `predicted` (n_T × n_y, the spline of
/// each row, missing samples filled), `predicted_std` (its posterior std), `rows` (per row:
/// name, λ, log10 λ/Δ³ with Δ the median step, σ, log likelihood, the criterion, filter
/// passes). On a run job the document's `times`, `row_names` and `depth_offset` are the job's
/// (the top level of the results); `horizon.windows` does not apply (the whole horizon).
pub fn smoothing_spline_json(problem: &Problem, times: &[f64], row_names: Option<&[String]>) -> Result<Value, JobFailure> {
    use estimator::baselines::smoothing_spline;
    let (n_t, n_y) = (problem.n_t(), problem.n_y());
    let mut predicted = Mat::<f64>::zeros(n_t, n_y);
    let mut std = Mat::<f64>::zeros(n_t, n_y);
    let mut rows = Vec::with_capacity(n_y);
    let step = smoothing_spline::median_step(times);
    for i in 0..n_y {
        let name = row_names.and_then(|r| r.get(i).cloned()).unwrap_or_else(|| format!("row {i}"));
        let y: Vec<f64> = (0..n_t).map(|k| problem.measurements[(k, i)]).collect();
        let fit = smoothing_spline::fit(times, &y, crate::runs::problem::SIGMA_V_FLOOR)
            .map_err(|e| JobFailure::new("baseline_error", format!("smoothing-spline, row {name}: {e}")))?;
        for k in 0..n_t {
            predicted[(k, i)] = fit.smoothed[k];
            std[(k, i)] = fit.smoothed_std[k];
        }
        rows.push(json!({
            "row": name,
            "lambda": fit.lambda,
            "log10_lambda_per_step_cubed": (fit.lambda / step.powi(3)).log10(),
            "sigma": fit.sigma,
            "log_likelihood": finite(fit.log_likelihood),
            "criterion": fit.criterion,
            "evaluations": fit.evaluations,
        }));
    }
    Ok(json!({
        "predicted": mat_to_json(&predicted),
        "predicted_std": mat_to_json(&std),
        "rows": rows,
    }))
}

/// The smoother's θ as a result document (θ, bias, C_k, the nominal reconstruction and J at θ).
fn smoother_json(problem: &Problem, z: &[f64], seconds: f64) -> Result<Value, JobFailure> {
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let n_theta = problem.n_theta();
    if z.len() < n_t * n_theta {
        return Err(JobFailure::new("solver_error", format!("smoother returned {} values, expected {}", z.len(), n_t * n_theta)));
    }
    let theta = Mat::from_fn(n_t, n_theta, |k, a| z[k * n_theta + a]);
    let bias: Vec<f64> = if problem.estimate_bias && z.len() >= n_t * n_theta + n_y { z[n_t * n_theta..n_t * n_theta + n_y].to_vec() } else { vec![0.0; n_y] };
    let predicted = Mat::from_fn(n_t, n_y, |k, i| bias[i] + (0..n_x).map(|j| theta[(k, i * n_x + j)] * problem.nominal_state[(k, j)]).sum::<f64>());
    let output_maps: Vec<Value> = (0..n_t).map(|k| mat_to_json(&Mat::from_fn(n_y, n_x, |i, j| theta[(k, i * n_x + j)]))).collect();
    let terms = estimator::cost::CostModel::new(problem).ok().and_then(|m| m.terms(z));
    Ok(json!({
        "theta": mat_to_json(&theta),
        "output_maps": output_maps,
        "bias": bias,
        "predicted": mat_to_json(&predicted),
        "cost": terms.map(|t| finite(t.total())),
        "cost_terms": terms.map(|t| json!({"logdet": finite(t.logdet), "residual": finite(t.residual), "prior": finite(t.prior)})),
        "timings": {"total": seconds},
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use estimator::format::{dense_measurement_noise, dense_prior, dense_state_covariance};
    use estimator::testing::{CovarianceKind, PriorKind, RandomProblemSpec, random_problem};
    use proptest::prelude::*;

    fn max_diff(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
        assert_eq!((a.nrows(), a.ncols()), (b.nrows(), b.ncols()));
        let mut m: f64 = 0.0;
        for i in 0..a.nrows() {
            for j in 0..a.ncols() {
                m = m.max((a[(i, j)] - b[(i, j)]).abs());
            }
        }
        m
    }

    /// The window's dense Σ_x, Σ_v and prior are exactly the full problem's dense matrices
    /// restricted to the window (the marginals), for every covariance and prior model.
    #[test]
    fn windows_are_the_marginals_of_the_full_problem() {
        let (n_t, n_x, n_y) = (9, 3, 2);
        let n_theta = n_x * n_y;
        for covariance in [CovarianceKind::Independent, CovarianceKind::Propagated, CovarianceKind::Dense] {
            for prior in [PriorKind::RandomWalk, PriorKind::Dense] {
                let p = random_problem(7, RandomProblemSpec { n_t, n_x, n_y, covariance, prior, bias: true, missing_fraction: 0.1 });
                let full_sx = dense_state_covariance(&p.state_covariance, n_t, n_x);
                let full_sv = dense_measurement_noise(&p.measurement_noise, n_t, n_y);
                let (full_mu, full_st) = dense_prior(&p.prior, n_t, n_theta);
                for (start, len) in [(0, n_t), (0, 4), (3, 4), (5, 4), (8, 1)] {
                    let w = slice_problem(&p, start, len);
                    w.validate().unwrap_or_else(|e| panic!("{covariance:?}/{prior:?} window {start}+{len}: {e}"));
                    let sx = dense_state_covariance(&w.state_covariance, len, n_x);
                    let want = sub(&full_sx, start * n_x, start * n_x, len * n_x, len * n_x);
                    assert!(max_diff(&sx, &want) < 1e-12, "{covariance:?} Σ_x window {start}+{len}: {}", max_diff(&sx, &want));
                    let sv = dense_measurement_noise(&w.measurement_noise, len, n_y);
                    assert!(max_diff(&sv, &sub(&full_sv, start * n_y, start * n_y, len * n_y, len * n_y)) == 0.0);
                    let (mu, st) = dense_prior(&w.prior, len, n_theta);
                    assert_eq!(mu, full_mu[start * n_theta..(start + len) * n_theta].to_vec());
                    let want = sub(&full_st, start * n_theta, start * n_theta, len * n_theta, len * n_theta);
                    assert!(max_diff(&st, &want) < 1e-12, "{prior:?} Σ_θ window {start}+{len}: {}", max_diff(&st, &want));
                    for k in 0..len {
                        for i in 0..n_y {
                            assert_eq!(w.measurements[(k, i)].to_bits(), p.measurements[(start + k, i)].to_bits());
                        }
                    }
                }
                assert_eq!(slice_problem(&p, 0, n_t), p, "the whole horizon is the problem itself");
            }
        }
    }

    fn profile_of(steps: usize) -> SeabedProfile {
        let v = |c: f64| (0..steps).map(|k| c + k as f64).collect::<Vec<f64>>();
        SeabedProfile {
            convention: crate::profile::CONVENTION,
            position_source: "reconstruction",
            t: v(0.0),
            x: v(1.0),
            y: v(2.0),
            vehicle_z: v(3.0),
            range_predicted: v(4.0),
            range_smoothed: v(5.0),
            seabed_z_predicted: v(6.0),
            seabed_z_smoothed: v(7.0),
            seabed_z_predicted_std: Some(v(8.0)),
            seabed_z_smoothed_std: None,
            seabed_z_measured: v(9.0),
            seabed_z_truth: None,
        }
    }

    /// Up to the row_result limit the event is the whole profile (what the results keep);
    /// beyond it a summary without per-step arrays.
    #[test]
    fn the_profile_event_carries_arrays_only_up_to_the_step_limit() {
        let short = profile_of(ROW_RESULT_MAX_STEPS);
        assert_eq!(profile_event(&short), serde_json::to_value(&short).unwrap());
        let long = profile_of(ROW_RESULT_MAX_STEPS + 1);
        let ev = profile_event(&long);
        assert_eq!(ev["steps"], json!(ROW_RESULT_MAX_STEPS + 1));
        assert_eq!(ev["arrays_in_results"], json!(true));
        assert_eq!(ev["position_source"], json!("reconstruction"));
        assert!(ev.get("t").is_none() && ev.get("seabed_z_smoothed").is_none(), "{ev}");
        assert!(ev.to_string().len() < 1_000);
    }

    #[test]
    fn the_request_hash_ignores_key_order_but_not_values() {
        let a: Value = serde_json::from_str(r#"{"inputs": {"problem": {"x": 1, "y": [1, 2]}}, "settings": {"posterior": false}}"#).unwrap();
        let b: Value = serde_json::from_str(r#"{"settings": {"posterior": false}, "inputs": {"problem": {"y": [1, 2], "x": 1}}}"#).unwrap();
        let c: Value = serde_json::from_str(r#"{"settings": {"posterior": true}, "inputs": {"problem": {"y": [1, 2], "x": 1}}}"#).unwrap();
        assert_eq!(request_hash("sdpgd", &a), request_hash("sdpgd", &b));
        assert_ne!(request_hash("sdpgd", &a), request_hash("sdpgd", &c));
        assert_ne!(request_hash("sdpgd", &a), request_hash("smoother", &a));
    }

    fn arb_json() -> impl Strategy<Value = Value> {
        let leaf = prop_oneof![
            Just(Value::Null),
            any::<bool>().prop_map(Value::Bool),
            any::<i64>().prop_map(|i| json!(i)),
            (-1e300f64..1e300).prop_map(|f| json!(f)),
            "[a-z_]{0,12}".prop_map(Value::String),
        ];
        leaf.prop_recursive(4, 48, 6, |inner| {
            prop_oneof![
                prop::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
                prop::collection::hash_map(
                    prop_oneof![
                        Just("inputs".to_string()), Just("problem".to_string()), Just("settings".to_string()),
                        Just("run".to_string()), Just("horizon".to_string()), Just("mode".to_string()),
                        Just("compare".to_string()), Just("grid".to_string()), Just("measurements".to_string()),
                        Just("warm_start".to_string()), Just("kind".to_string()), "[a-z]{1,8}"
                    ],
                    inner,
                    0..6
                )
                .prop_map(|m| Value::Object(m.into_iter().collect())),
            ]
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

        /// Garbage never panics the decoders: it is accepted or refused with a field and reason.
        #[test]
        fn execute_decoder_survives_garbage(body in arb_json(), process in prop_oneof![Just("sdpgd"), Just("smoother"), Just("sonar-slam"), Just("x")]) {
            match decode_execute(process, &body) {
                Ok(req) => {
                    if let JobInputs::Inline { problem } = &req.inputs {
                        let _ = check_inline_problem(problem);
                    }
                }
                Err(e) => {
                    prop_assert!(!e.to_string().is_empty());
                    prop_assert!(e.http_status().is_client_error(), "{e:?}");
                }
            }
        }

        /// Random bytes into the JSON front door: an error naming `body`, never a panic.
        #[test]
        fn json_text_decoder_survives_bytes(bytes in prop::collection::vec(any::<u8>(), 0..200)) {
            if let Ok(v) = crate::error::parse_json_text(&bytes, "body") {
                let _ = decode_execute("sdpgd", &v);
            }
        }

        /// Problems with one entry corrupted are refused with a path inside the problem.
        #[test]
        fn corrupted_problems_name_the_field(seed in 0u64..50, row in 0usize..5, col in 0usize..2, junk in prop_oneof![Just(json!("x")), Just(json!([1, 2])), Just(json!({})), Just(json!(true))]) {
            let (p, _) = estimator::testing::synthetic_example(seed, 5);
            let mut v = estimator::format::problem_to_structured_json(&p).unwrap();
            v["measurements"][row][col] = junk;
            let e = check_inline_problem(&v).unwrap_err();
            prop_assert!(e.field().unwrap_or("").starts_with("inputs.problem.measurements"), "{e:?}");
        }
    }
}
