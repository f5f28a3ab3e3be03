//! Estimation problems built from runs: the thesis' problem variations.
//!
//! [`build_problem`] turns a recorded [`Run`] into an [`estimator::Problem`] with states
//! `[x y z vx vy vz]` (world frame, the run's `frame`) and one output per requested row
//! (`x`, `y`, `depth`, in the order asked). It is a pipeline of named stages
//! (`stages`, [`noise`]):
//!
//! 1. **select streams**: the streams the variant needs;
//! 2. **common times**: the common span of those streams, the window, and the sample times —
//!    by default the depth beam's own time stamps (**recorded sampling**: every sample as
//!    recorded, an invalid one missing, no low-pass of the signal being estimated), or with
//!    `rate_hz` a uniform grid onto which every stream is resampled with a zero-phase
//!    anti-aliasing low-pass (the thesis' preprocessing); a sample time without valid data on
//!    both sides within `max_gap_s` is **missing** (NaN), never filled;
//! 3. **measured state**: dead reckoning of position from the DVL body velocities and the
//!    attitude (p_{k+1} = p_k + R_k v_k Δt, at the DVL's own rate), brought to the sample times
//!    (and to the model grid);
//! 4. **nominal state**: the vehicle model (the run's, or identified from the run by
//!    [`estimator::sysid`]) on the model grid, uniform at `rate_hz` or `model_rate_hz`; x̄ is the
//!    model simulated there from the first measured state with the inputs
//!    (`input = "reference"`: velocity commands and the closed-loop model; `"control"`: thruster
//!    commands), brought to the sample times by linear interpolation;
//! 5. **measurements**: x and y are the dead-reckoned positions (or, for
//!    `variant = "visual_slam"`, the run's `positions` stream); **depth is the beam range
//!    (`ranges` column `range_beam`, 0 = the thesis' `dvl_sonar0`) minus its first valid value**,
//!    as the thesis did; the offset is kept in [`BuiltProblem::depth_offset`] so results can be
//!    turned back into ranges and seabed elevations;
//! 6. **ground truth** at the sample times, when the run has it;
//! 7. **noise scales and prior** ([`NoisePreset`]: by default chosen by the evidence), and the
//!    problem;
//! 8. the sonar-SLAM baseline's **navigation input** on the same samples.

#![allow(non_snake_case)]

use faer::Mat;
use serde::{Deserialize, Serialize};

use estimator::baselines::sonar_slam::Navigation;
use estimator::preprocess;
use estimator::sysid::{IdentificationReport, ModelStructure};
use estimator::{Problem, Solution};

use super::model::{Run, RunError, VehicleModel};

pub mod noise;
mod stages;

pub use noise::{RowNoiseChoice, SIGMA_V_FLOOR, smooth_fit_noise_std};
use stages::spec_err;

/// One output row of the problem.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum OutputRow {
    /// World x position (north in NED).
    X,
    /// World y position (east in NED).
    Y,
    /// The seabed range (beam `range_beam`) minus its first valid value.
    Depth,
}

impl OutputRow {
    /// The row's name as in the spec (`"x"`, `"y"`, `"depth"`).
    pub fn name(self) -> &'static str {
        match self {
            OutputRow::X => "x",
            OutputRow::Y => "y",
            OutputRow::Depth => "depth",
        }
    }
}

/// Which input drives the model.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum InputChoice {
    /// Velocity commands (the thesis' *reference input*) with the closed-loop model.
    #[default]
    Reference,
    /// Thruster commands (the thesis' *control input*).
    Control,
}

/// The thesis' problem variations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// All requested rows at once on the model's nominal state.
    #[default]
    Direct,
    /// Positions first (rows x, y), then depth on the estimated positions
    /// ([`BuiltProblem::depth_stage`]).
    TwoStage,
    /// The run's `positions` stream (e.g. a TUM trajectory from visual SLAM) as the x / y
    /// measurement instead of dead reckoning.
    VisualSlam,
}

/// Noise scales and prior.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum NoisePreset {
    /// Derived from the data (default): σ_v per row from the residual of a smooth (7-point local
    /// quadratic) fit of the measurement, floored at 1 mm (for the depth row the fit is made on
    /// the beam at its own rate and scaled by the resampling's noise gain:
    /// [`BuiltProblem::depth_noise_std`]); an independent Σ_x = diag of the mean
    /// squared deviation of the measured state (dead reckoning, depth sensor, DVL velocities)
    /// from the nominal state x̄ on this run, i.e. Cov(x_k − x̄_k) as the run shows it (floor
    /// 1e-8); a random-walk prior centred on the least-squares constant output map, with Σ_θ0
    /// and Σ_η scaled to that map's misfit and its step-to-step change. Why: method note §8, a
    /// Σ_x much larger than the model's real error lets the model explain the data as state
    /// deviation instead of fitting it. (A propagated Σ_x with Σ_w from the one-step prediction
    /// error was tried first: on the recorded thesis runs the DVL noise inflates Σ_w, the
    /// propagated position variance grows like k³, and C_k x̄_k drifted 1.3 m RMS from the
    /// range while the smoothed reconstruction stayed on it.)
    #[default]
    Data,
    /// Chosen by the evidence: σ_v, the prior's Σ_η and Σ_θ0 per row by type-II maximum
    /// likelihood, exact by the Kalman prediction-error decomposition
    /// ([`estimator::evidence`]), starting from the `data` preset's values; Σ_x scaled so that
    /// its output contribution is at most 1e-4 of σ_v² (the evidence cannot tell it from
    /// σ_v). A `measurement_std` or `state_std` given by the caller is used as given. The
    /// choices are in [`BuiltProblem::noise_choice`] and the note.
    Evidence,
    /// As `evidence`, but the prior's scales (Σ_η and Σ_θ0 relative to σ_v², which alone decide
    /// the map) chosen by generalised cross-validation of the smoothed map
    /// ([`estimator::evidence::Criterion::CrossValidation`]); σ_v then by the likelihood at that
    /// ratio; the choice kept is the smoother of GCV's and the likelihood's. Cross-validation
    /// estimates the map's error at the samples whatever the prior, where the likelihood of the
    /// random-walk prior reads the relief's correlated steps as less noise. Not the default:
    /// measured better at σ = 0.1 m and worse on noise-free rough seabeds
    /// (docs/experiments/issue16-cross-validation.md).
    CrossValidation,
    /// The thesis' settings: independent Σ_x = 5·I per step, σ_v = 0.01 (Σ_v = 1e-4),
    /// random-walk prior with Σ_η = I, Σ_θ0 = I and prior C = [1 … 1]. Kept for reproducing
    /// the thesis; it gives reconstructions about 1 m off on synthetic depth profiles (§8).
    Thesis,
}

/// Where the vehicle model comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ModelChoice {
    /// The run's model when it has one at the problem's sample time, else a grey box identified
    /// from the run.
    #[default]
    Auto,
    /// The run's model (error if it has none or its `dt` is not 1 / the model rate: `rate_hz`
    /// when given, else `model_rate_hz`).
    Run,
    /// Identify from the run itself (`{"identify": "grey_box"}` or `"black_box"`).
    #[schema(value_type = crate::schema::ModelStructure)]
    Identify(ModelStructure),
}

/// What to build from a run (the `problem` object of an execute request on a run).
/// Every field is optional; the defaults are given per field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ProblemSpec {
    /// Output rows, in order; default `["x", "y", "depth"]`.
    pub rows: Vec<OutputRow>,
    /// Input; default `"reference"`.
    pub input: InputChoice,
    /// Sample the problem on a uniform grid at this rate, Hz, every stream resampled with a
    /// zero-phase anti-aliasing low-pass (the thesis' mode; it used 2–6 Hz). Default: absent,
    /// the samples as recorded (the depth beam's own time stamps; with no depth row the
    /// `positions` of `visual_slam` or the DVL's).
    pub rate_hz: Option<f64>,
    /// The model's rate when `rate_hz` is absent, Hz: the model's dt = 1/model_rate_hz, the
    /// model is identified and the nominal state simulated on a uniform grid at this rate and
    /// brought to the sample times by linear interpolation; default 2.0.
    pub model_rate_hz: f64,
    /// Variation; default `"direct"`.
    pub variant: Variant,
    /// Noise scales; default `"evidence"`.
    pub noise: NoisePreset,
    /// Override σ_v per row (standard deviations, one per entry of `rows`).
    pub measurement_std: Option<Vec<f64>>,
    /// Override the state covariance: an independent Σ_x = diag(state_std²) per step (6 entries).
    pub state_std: Option<Vec<f64>>,
    /// Keep at most this many steps (from the start of the window); default all.
    pub max_steps: Option<usize>,
    /// Window start, s on the run's clock; default the start of the common span.
    pub start_s: Option<f64>,
    /// Window end, s on the run's clock; default the end of the common span.
    pub end_s: Option<f64>,
    /// Vehicle model; default `"auto"`.
    pub model: ModelChoice,
    /// Which `ranges` column is the depth measurement; default 0 (`dvl_sonar0`).
    pub range_beam: usize,
    /// Ranges above this (m) are invalid; default 200.
    pub max_range_m: f64,
    /// A sample time inside a gap longer than this (s) between valid samples is missing; default 2.0.
    pub max_gap_s: f64,
    /// Estimate a constant output bias; default false.
    pub estimate_bias: bool,
    /// Position at the first DVL sample, `[x, y, z]` in the run's frame; default the ground
    /// truth there when the run has it, else the first `positions` sample, else the origin
    /// (z from the depth sensor when the run has one).
    pub initial_position: Option<[f64; 3]>,
    /// Fraction of the samples used to identify the model when it is identified here (the rest
    /// validates it, thesis Table 5-2); default 0.7.
    pub identification_fraction: f64,
}

impl Default for ProblemSpec {
    fn default() -> Self {
        ProblemSpec {
            rows: vec![OutputRow::X, OutputRow::Y, OutputRow::Depth],
            input: InputChoice::Reference,
            rate_hz: None,
            model_rate_hz: 2.0,
            variant: Variant::Direct,
            noise: NoisePreset::Evidence,
            measurement_std: None,
            state_std: None,
            max_steps: None,
            start_s: None,
            end_s: None,
            model: ModelChoice::Auto,
            range_beam: 0,
            max_range_m: 200.0,
            max_gap_s: 2.0,
            estimate_bias: false,
            initial_position: None,
            identification_fraction: 0.7,
        }
    }
}

/// How to identify a vehicle model to store with a run (`PUT /runs/{id}/model` with
/// `{"identify": {…}}`). Every field is optional.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct IdentifySpec {
    /// `"grey_box"` (default, 9 + 3·n_u parameters) or `"black_box"` (36 + 6·n_u + 18).
    #[schema(value_type = crate::schema::ModelStructure)]
    pub structure: ModelStructure,
    /// Identify from this run (e.g. a chirp run over the same vehicle); default the run the
    /// model is stored with. Its inputs must have the same columns.
    pub from_run: Option<String>,
    /// Sample rate, Hz (the model's dt = 1/rate_hz; jobs use a stored model only at that
    /// rate); default 2.0.
    pub rate_hz: f64,
    /// Input; default `"reference"`.
    pub input: InputChoice,
    /// Window start, s on the source run's clock; default the start of its common span.
    pub start_s: Option<f64>,
    /// Window end, s on the source run's clock; default the end of its common span.
    pub end_s: Option<f64>,
    /// Fraction of the samples that identify (the rest validates, thesis Table 5-2); default 0.7.
    pub identification_fraction: f64,
    /// A sample time inside a gap longer than this (s) between valid samples is missing; default 2.0.
    pub max_gap_s: f64,
}

impl Default for IdentifySpec {
    fn default() -> Self {
        let p = ProblemSpec::default();
        IdentifySpec {
            structure: ModelStructure::GreyBox,
            from_run: None,
            rate_hz: p.model_rate_hz,
            input: p.input,
            start_s: None,
            end_s: None,
            identification_fraction: p.identification_fraction,
            max_gap_s: p.max_gap_s,
        }
    }
}

/// Identify a vehicle model from `run` as the problem builder does for `"model": {"identify":
/// …}` (same preprocessing, the measured state, body-frame velocities when the attitude is
/// known throughout); errors name `identify.<field>` or the run's field.
pub fn identify_model(run: &Run, spec: &IdentifySpec) -> Result<(VehicleModel, IdentificationReport), RunError> {
    let ps = ProblemSpec {
        rows: vec![OutputRow::X, OutputRow::Y],
        input: spec.input,
        rate_hz: Some(spec.rate_hz),
        start_s: spec.start_s,
        end_s: spec.end_s,
        model: ModelChoice::Identify(spec.structure),
        identification_fraction: spec.identification_fraction,
        max_gap_s: spec.max_gap_s,
        ..ProblemSpec::default()
    };
    let built = build_problem(run, &ps).map_err(|e| match e.field.strip_prefix("problem.") {
        Some(f) => RunError::new(format!("identify.{f}"), e.reason),
        None => e,
    })?;
    let mut model = built.model;
    model.source = model.source.map(|s| s.replacen("identified from the run", &format!("identified from run \"{}\"", run.name), 1));
    let report = built.identification.ok_or_else(|| RunError::new("identify", "the model was not identified"))?;
    Ok((model, report))
}

/// Ground truth at the sample times (when the run has it); NaN where unknown.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruthOutputs {
    /// The true outputs, n_T × n_y, in the problem's row order (true x, y; the noise-free range
    /// minus the same offset as the measurement).
    pub outputs: Mat<f64>,
    /// True positions, n_T × 3 (NaN when the run has no ground-truth position).
    pub position: Mat<f64>,
    /// Noise-free range of the depth beam (not offset), n_T (NaN when unknown).
    pub range: Vec<f64>,
}

/// A problem built from a run, with everything needed to interpret its results.
#[derive(Clone, Debug)]
pub struct BuiltProblem {
    /// The estimation problem (states `[x y z vx vy vz]`, outputs = `row_names`). For
    /// `variant = "two_stage"` this is the first stage (the position rows); build the second
    /// with [`BuiltProblem::depth_stage`].
    pub problem: Problem,
    /// Sample times, s on the run's clock, n_T.
    pub times: Vec<f64>,
    /// The rows of `problem`, in its output order.
    pub rows: Vec<OutputRow>,
    /// Their names (`"x"`, `"y"`, `"depth"`).
    pub row_names: Vec<String>,
    /// Dead-reckoned positions at the sample times, n_T × 3 (NaN where lost).
    pub dead_reckoned: Mat<f64>,
    /// The measured state (dead-reckoned positions, z from the depth sensor when there is one,
    /// and the world velocities R_k v_k), n_T × 6.
    pub measured_state: Mat<f64>,
    /// The attitude [roll, pitch, yaw] (rad, the run's frame) at the sample times, NaN where
    /// it is missing: the velocity frame of body-frame models.
    pub attitude: Vec<[f64; 3]>,
    /// The inputs at the sample times, n_T × n_u.
    pub inputs: Mat<f64>,
    /// The depth measurement (range minus `depth_offset`), n_T, NaN = missing; `None` without
    /// a depth row.
    pub depth_measurement: Option<Vec<f64>>,
    /// The first valid range of the depth beam on the sample times, subtracted from the depth
    /// measurement: `range_k = depth_measurement_k + depth_offset`; `None` without a depth row.
    pub depth_offset: Option<f64>,
    /// Ground truth at the sample times, when the run has any.
    pub ground_truth: Option<GroundTruthOutputs>,
    /// The model used (A, B at dt = 1 / the model rate).
    pub model: VehicleModel,
    /// Its identification report, when identified here.
    pub identification: Option<IdentificationReport>,
    /// The sonar-SLAM baseline's input on the same sample times (NED; ranges not offset).
    pub navigation: Navigation,
    /// What was chosen for the noise scales and why (human-readable).
    pub noise_note: String,
    /// The spectral check of the depth beam's raw range in the window (longest run of valid
    /// samples, at most the last 8192, at the beam's own rate, linear trend removed, 99 % of
    /// the energy): the minimum sample rate that keeps the seabed's band (the thesis
    /// justified 6 Hz this way). `None` without a depth row or with too few samples.
    pub range_spectrum: Option<preprocess::SpectralReport>,
    /// How the sample times were chosen.
    pub sampling: Sampling,
    /// The evidence's per-row choice of the noise scales (`noise: "evidence"`).
    pub noise_choice: Option<Vec<RowNoiseChoice>>,
    /// The depth row's measurement-noise std (m) under `noise: "data"`: estimated on the depth
    /// beam at its own rate (where a 7-point local fit spans the least seabed relief) and
    /// carried through the resampling chain ([`preprocess::resample_noise_gain`]). `None`
    /// without a depth row or too few samples (the fit on the resampled row is used then).
    pub depth_noise_std: Option<f64>,
    /// The spec it was built from.
    pub spec: ProblemSpec,
}

/// A serialisable summary of a [`BuiltProblem`] (for job records and results).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BuiltSummary {
    pub n_t: usize,
    /// The sample rate: `rate_hz` (uniform sampling) or the median rate of the recorded times.
    pub rate_hz: f64,
    pub sampling: Sampling,
    pub t_start: f64,
    pub t_end: f64,
    pub rows: Vec<String>,
    pub variant: Variant,
    pub input: InputChoice,
    pub depth_offset: Option<f64>,
    pub has_ground_truth: bool,
    pub missing_measurements: usize,
    pub model: VehicleModel,
    pub identification: Option<IdentificationReport>,
    pub noise_note: String,
    pub noise_choice: Option<Vec<RowNoiseChoice>>,
    pub range_spectrum: Option<preprocess::SpectralReport>,
}

/// How the sample times of a problem were chosen.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "mode", rename_all = "snake_case")]
pub enum Sampling {
    /// The time stamps of `stream` as recorded (median rate `median_rate_hz`).
    Recorded { stream: String, median_rate_hz: f64 },
    /// A uniform grid at `rate_hz` (anti-aliased resampling).
    Uniform { rate_hz: f64 },
}

impl Sampling {
    /// The sample rate (uniform) or the median rate of the recorded times.
    pub fn rate_hz(&self) -> f64 {
        match self {
            Sampling::Recorded { median_rate_hz, .. } => *median_rate_hz,
            Sampling::Uniform { rate_hz } => *rate_hz,
        }
    }
}

impl BuiltProblem {
    /// The summary of what was built.
    pub fn summary(&self) -> BuiltSummary {
        let m = &self.problem.measurements;
        let mut missing = 0;
        for k in 0..m.nrows() {
            for i in 0..m.ncols() {
                missing += (!m[(k, i)].is_finite()) as usize;
            }
        }
        BuiltSummary {
            n_t: self.times.len(),
            rate_hz: self.sampling.rate_hz(),
            sampling: self.sampling.clone(),
            t_start: self.times[0],
            t_end: *self.times.last().unwrap(),
            rows: self.row_names.clone(),
            variant: self.spec.variant,
            input: self.spec.input,
            depth_offset: self.depth_offset,
            has_ground_truth: self.ground_truth.is_some(),
            missing_measurements: missing,
            model: self.model.clone(),
            identification: self.identification.clone(),
            noise_note: self.noise_note.clone(),
            noise_choice: self.noise_choice.clone(),
            range_spectrum: self.range_spectrum.clone(),
        }
    }

    /// Range (m) from a depth-row value (measurement or reconstruction): value + offset.
    pub fn to_range(&self, depth_value: f64) -> Option<f64> {
        self.depth_offset.map(|o| depth_value + o)
    }

    /// Seabed elevation (world z of the seabed, NED: positive down) under the vehicle at step
    /// k from a depth-row value: vehicle depth + range (the beam taken as vertical, as the
    /// thesis did).
    pub fn seabed_z(&self, k: usize, depth_value: f64) -> Option<f64> {
        let r = self.to_range(depth_value)?;
        let z = self.navigation.depth.as_ref().map(|d| d[k]).unwrap_or(self.measured_state[(k, 2)]);
        Some(z + r)
    }

    /// The two-stage variant's second stage: the depth row on the estimated positions.
    /// `estimated` is n_T × (rows of the first stage), in the first stage's row order, e.g.
    /// `solution.predicted` (C_k x̄_k) or `solution.smoothed` of the first stage; its columns
    /// replace the nominal state's x (and y), and the depth problem is built on that state with
    /// the same noise preset.
    pub fn depth_stage(&self, estimated: &Mat<f64>) -> Result<Problem, RunError> {
        let depth = self
            .depth_measurement
            .as_ref()
            .ok_or_else(|| RunError::new("problem.variant", "the depth stage needs the depth row"))?;
        let n_t = self.times.len();
        if estimated.nrows() != n_t || estimated.ncols() != self.rows.len() {
            return Err(RunError::new(
                "estimated",
                format!("must be {n_t}x{} (the first stage's reconstruction), found {}x{}", self.rows.len(), estimated.nrows(), estimated.ncols()),
            ));
        }
        let mut nominal = self.problem.nominal_state.clone();
        for (c, row) in self.rows.iter().enumerate() {
            let j = match row {
                OutputRow::X => 0,
                OutputRow::Y => 1,
                OutputRow::Depth => continue,
            };
            for k in 0..n_t {
                let v = estimated[(k, c)];
                if !v.is_finite() {
                    return Err(RunError::new(format!("estimated[{k}][{c}]"), "must be finite"));
                }
                nominal[(k, j)] = v;
            }
        }
        let y = Mat::from_fn(n_t, 1, |k, _| depth[k]);
        let (p, _, _) = noise::problem_with_noise(&self.spec, &[OutputRow::Depth], &y, &nominal, &self.measured_state, self.depth_noise_std)?;
        Ok(p)
    }
}

fn check_spec(spec: &ProblemSpec) -> Result<(), RunError> {
    if spec.rows.is_empty() {
        return Err(spec_err("rows", "needs at least one of \"x\", \"y\", \"depth\""));
    }
    for (i, r) in spec.rows.iter().enumerate() {
        if spec.rows[..i].contains(r) {
            return Err(spec_err(&format!("rows[{i}]"), format!("\"{}\" is listed twice", r.name())));
        }
    }
    if let Some(r) = spec.rate_hz {
        if !(r.is_finite() && r > 0.0 && r <= 100.0) {
            return Err(spec_err("rate_hz", "must be in (0, 100] Hz (the thesis used 2 to 6 Hz), or absent for the samples as recorded"));
        }
    }
    if !(spec.model_rate_hz.is_finite() && spec.model_rate_hz > 0.0 && spec.model_rate_hz <= 100.0) {
        return Err(spec_err("model_rate_hz", "must be in (0, 100] Hz"));
    }
    if !(spec.max_range_m.is_finite() && spec.max_range_m > 0.0) {
        return Err(spec_err("max_range_m", "must be a positive number of metres"));
    }
    if !(spec.max_gap_s.is_finite() && spec.max_gap_s > 0.0) {
        return Err(spec_err("max_gap_s", "must be a positive number of seconds"));
    }
    if let Some(n) = spec.max_steps {
        if n < 3 {
            return Err(spec_err("max_steps", "must be at least 3"));
        }
    }
    if let (Some(a), Some(b)) = (spec.start_s, spec.end_s) {
        if !(b > a) {
            return Err(spec_err("end_s", "must be after start_s"));
        }
    }
    for (f, v) in [("start_s", spec.start_s), ("end_s", spec.end_s)] {
        if v.is_some_and(|v| !v.is_finite()) {
            return Err(spec_err(f, "must be finite"));
        }
    }
    if let Some(s) = &spec.measurement_std {
        if s.len() != spec.rows.len() {
            return Err(spec_err("measurement_std", format!("must have one entry per row ({}), found {}", spec.rows.len(), s.len())));
        }
        if let Some(i) = s.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(spec_err(&format!("measurement_std[{i}]"), "must be a positive standard deviation"));
        }
    }
    if let Some(s) = &spec.state_std {
        if s.len() != 6 {
            return Err(spec_err("state_std", format!("must have 6 entries (x y z vx vy vz), found {}", s.len())));
        }
        if let Some(i) = s.iter().position(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(spec_err(&format!("state_std[{i}]"), "must be a positive standard deviation"));
        }
    }
    if let Some(p) = spec.initial_position {
        if p.iter().any(|v| !v.is_finite()) {
            return Err(spec_err("initial_position", "must be finite"));
        }
    }
    if !(spec.identification_fraction > 0.0 && spec.identification_fraction <= 1.0) {
        return Err(spec_err("identification_fraction", "must be in (0, 1]"));
    }
    match spec.variant {
        Variant::TwoStage => {
            if !spec.rows.contains(&OutputRow::Depth) || spec.rows.len() < 2 {
                return Err(spec_err("variant", "two_stage needs the depth row and at least one position row (x or y)"));
            }
        }
        Variant::VisualSlam => {
            if !spec.rows.iter().any(|r| *r != OutputRow::Depth) {
                return Err(spec_err("variant", "visual_slam measures x / y from the `positions` stream: request row x or y"));
            }
        }
        Variant::Direct => {}
    }
    Ok(())
}


/// Build the problem `spec` asks for from `run`: the stages of the module documentation in
/// order. Errors name the run field (or `problem.<field>` for a bad spec) and the reason.
pub fn build_problem(run: &Run, spec: &ProblemSpec) -> Result<BuiltProblem, RunError> {
    run.validate()?;
    check_spec(spec)?;
    let streams = stages::select_streams(run, spec)?;
    let t = stages::sample_times(&streams, spec)?;
    let dr = stages::dead_reckon(run, &streams, spec)?;
    let measured = stages::measured_state(run, &streams, &dr, &t.times, &t.opts)?;
    let on_grid = if t.model_grid_is_sampling() { measured.clone() } else { stages::measured_state(run, &streams, &dr, &t.model_times, &t.model_opts)? };
    if (0..6).any(|j| !on_grid.state[(0, j)].is_finite()) {
        return Err(RunError::new(
            "dvl_velocity",
            format!("no valid velocity / attitude at the first model step t = {:.3} s: the nominal state starts there", t.model_times[0]),
        ));
    }
    let u_grid = stages::inputs_at(&streams, &t.model_times, &t.model_opts, true)?;
    let inputs = if t.model_grid_is_sampling() { u_grid.clone() } else { stages::inputs_at(&streams, &t.times, &t.opts, false)? };
    let (model, identification) = stages::vehicle_model(run, &streams, spec, &t.model_times, &on_grid, &u_grid)?;
    let nominal = stages::nominal_state(&model, &on_grid, &u_grid, &t.model_times, &t.times)?;
    let m = stages::measurements(spec, &streams, &t, &measured)?;
    let ground_truth = stages::ground_truth(run, spec, &streams, &t, &m.rows, m.depth_offset)?;
    let (problem, noise_note, noise_choice) = noise::problem_with_noise(spec, &m.rows, &m.y, &nominal, &measured.state, m.depth_noise_std)?;
    let navigation = stages::navigation_input(run, &streams, &t, &measured, m.range.clone())?;
    Ok(BuiltProblem {
        problem,
        times: t.times,
        row_names: m.rows.iter().map(|r| r.name().to_string()).collect(),
        rows: m.rows,
        dead_reckoned: measured.dead_reckoned,
        measured_state: measured.state,
        attitude: measured.attitude,
        inputs,
        depth_measurement: m.depth_measurement,
        depth_offset: m.depth_offset,
        ground_truth,
        model,
        identification,
        navigation,
        noise_note,
        range_spectrum: m.range_spectrum,
        depth_noise_std: m.depth_noise_std,
        sampling: t.sampling,
        noise_choice,
        spec: spec.clone(),
    })
}

/// Re-export for callers that hold a first-stage [`Solution`]: the two-stage variant's second
/// stage on `solution.predicted` (the thesis' reconstruction C_k x̄_k).
pub fn depth_stage_from_solution(built: &BuiltProblem, solution: &Solution) -> Result<Problem, RunError> {
    built.depth_stage(&solution.predicted)
}
