//! Estimation problems built from runs: the thesis' problem variations.
//!
//! [`build_problem`] turns a recorded [`Run`] into an [`estimator::Problem`] with states
//! `[x y z vx vy vz]` (world frame, the run's `frame`) and one output per requested row
//! (`x`, `y`, `depth`, in the order asked), sampled on a uniform grid at `rate_hz`.
//!
//! Steps (each a documented function of [`estimator::preprocess`]):
//! 1. the common time span of the streams the variant needs; the uniform sample times;
//! 2. invalid values flagged as missing (non-finite, ranges ≤ 0 or > `max_range_m`);
//! 3. dead reckoning of position from the DVL body velocities and the attitude
//!    (p_{k+1} = p_k + R_k v_k Δt, at the DVL's own rate), then every stream resampled to the
//!    sample times with a zero-phase anti-aliasing low-pass; a sample time without valid data on
//!    both sides within `max_gap_s` is **missing** (NaN), never filled;
//! 4. the vehicle model (the run's, or identified from the run by [`estimator::sysid`]);
//! 5. the nominal state x̄: the model simulated from the first measured state with the
//!    resampled inputs (`input = "reference"`: velocity commands and the closed-loop model;
//!    `"control"`: thruster commands);
//! 6. the measurements: x and y are the dead-reckoned positions (or, for
//!    `variant = "visual_slam"`, the run's `positions` stream); **depth is the beam range
//!    (`ranges` column `range_beam`, 0 = the thesis' `dvl_sonar0`) minus its first valid value**,
//!    as the thesis did; the offset is kept in [`BuiltProblem::depth_offset`] so results can be
//!    turned back into ranges and seabed elevations;
//! 7. noise scales and the prior ([`NoisePreset`]).

use faer::Mat;
use serde::{Deserialize, Serialize};

use estimator::Problem;
use estimator::sysid::{IdentificationReport, ModelStructure};

use super::model::{Run, RunError, VehicleModel};

/// One output row of the problem.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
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
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InputChoice {
    /// Velocity commands (the thesis' *reference input*) with the closed-loop model.
    #[default]
    Reference,
    /// Thruster commands (the thesis' *control input*).
    Control,
}

/// The thesis' problem variations.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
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
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoisePreset {
    /// Derived from the data (default): σ_v per row from the residual of a smooth (local
    /// quadratic) fit of the measurement, floored at 1 mm; the propagated state covariance with
    /// Σ_w = the model's one-step prediction-error covariance (diagonal) on the run and Σ_x0 from
    /// the same; a random-walk prior centred on the least-squares constant output map with a
    /// step covariance matched to the measurement's rate of change. Method note §8 explains why:
    /// a Σ_x much larger than the model's real error lets the model explain the data as state
    /// deviation instead of fitting it.
    #[default]
    Data,
    /// The thesis' settings: independent Σ_x = 5·I per step, σ_v = 0.01 (Σ_v = 1e-4),
    /// random-walk prior with Σ_η = I, Σ_θ0 = I and prior C = [1 … 1]. Kept for reproducing
    /// the thesis; it gives reconstructions about 1 m off on synthetic depth profiles (§8).
    Thesis,
}

/// Where the vehicle model comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelChoice {
    /// The run's model when it has one at the problem's sample time, else a grey box identified
    /// from the run.
    #[default]
    Auto,
    /// The run's model (error if it has none or its `dt` is not 1/`rate_hz`).
    Run,
    /// Identify from the run itself (`{"identify": "grey_box"}` or `"black_box"`).
    Identify(ModelStructure),
}

/// What to build from a run (the `problem` object of an execute request on a run).
/// Every field is optional; the defaults are given per field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProblemSpec {
    /// Output rows, in order; default `["x", "y", "depth"]`.
    pub rows: Vec<OutputRow>,
    /// Input; default `"reference"`.
    pub input: InputChoice,
    /// Sample rate of the problem, Hz; default 2.0 (the thesis used 2–6 Hz).
    pub rate_hz: f64,
    /// Variation; default `"direct"`.
    pub variant: Variant,
    /// Noise scales; default `"data"`.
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
}

impl Default for ProblemSpec {
    fn default() -> Self {
        ProblemSpec {
            rows: vec![OutputRow::X, OutputRow::Y, OutputRow::Depth],
            input: InputChoice::Reference,
            rate_hz: 2.0,
            variant: Variant::Direct,
            noise: NoisePreset::Data,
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
        }
    }
}

/// Ground truth at the sample times (when the run has it); NaN where unknown.
#[derive(Clone, Debug, PartialEq)]
pub struct GroundTruthOutputs {
    /// The true outputs, n_T × n_y, in the problem's row order (true x, y; noise-free range
    /// minus the same offset as the measurement).
    pub outputs: Mat<f64>,
    /// True positions n_T × 3 (NaN when the run has no ground-truth position).
    pub position: Mat<f64>,
    /// Noise-free range of the depth beam (not offset), n_T (NaN when unknown).
    pub range: Vec<f64>,
}

/// Samples for the sonar-SLAM baseline on the same sample times.
#[derive(Clone, Debug, PartialEq)]
pub struct NavigationSamples {
    /// Sample times, s.
    pub times: Vec<f64>,
    /// DVL body velocity [u v w], n_T × 3.
    pub velocity_body: Mat<f64>,
    /// Attitude [roll pitch yaw], n_T × 3 (yaw unwrapped).
    pub attitude: Mat<f64>,
    /// The depth beam's range (not offset), n_T.
    pub range: Vec<f64>,
    /// Measured vehicle depth (world z), n_T (dead-reckoned z when the run has no depth stream).
    pub depth: Vec<f64>,
}

/// A problem built from a run, with everything needed to interpret its results.
#[derive(Clone, Debug)]
pub struct BuiltProblem {
    /// The estimation problem (states `[x y z vx vy vz]`, outputs = `row_names`).
    pub problem: Problem,
    /// Sample times, s on the run's clock, n_T.
    pub times: Vec<f64>,
    /// The rows, in the problem's output order.
    pub rows: Vec<OutputRow>,
    /// Their names (`"x"`, `"y"`, `"depth"`).
    pub row_names: Vec<String>,
    /// Dead-reckoned positions at the sample times, n_T × 3 (NaN where lost).
    pub dead_reckoned: Mat<f64>,
    /// The measured state (dead-reckoned / depth-sensor positions and world velocities), n_T × 6.
    pub measured_state: Mat<f64>,
    /// The inputs at the sample times, n_T × n_u.
    pub inputs: Mat<f64>,
    /// The first valid range of the depth beam, subtracted from the depth measurement
    /// (`range = depth_measurement + depth_offset`); `None` without a depth row.
    pub depth_offset: Option<f64>,
    /// Ground truth at the sample times.
    pub ground_truth: Option<GroundTruthOutputs>,
    /// The model used.
    pub model: VehicleModel,
    /// Its identification report, when identified here.
    pub identification: Option<IdentificationReport>,
    /// The sonar-SLAM baseline's inputs on the same samples.
    pub navigation: NavigationSamples,
    /// What was chosen for the noise scales and why (human-readable).
    pub noise_note: String,
    /// The spec it was built from (after defaults).
    pub spec: ProblemSpec,
}

/// Build the problem `spec` asks for from `run`. Errors name the run field (or `problem.<field>`
/// for a bad spec) and the reason.
pub fn build_problem(run: &Run, spec: &ProblemSpec) -> Result<BuiltProblem, RunError> {
    run.validate()?;
    let _ = spec;
    Err(RunError::new("problem", "the problem builder is being implemented"))
}
