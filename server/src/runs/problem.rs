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

#![allow(non_snake_case)]

use faer::Mat;
use serde::{Deserialize, Serialize};

use estimator::baselines::sonar_slam::Navigation;
use estimator::preprocess::{self, ResampleOptions};
use estimator::problem::{MeasurementNoise, PerStep, Prior, SdpScaling, StateCovariance};
use estimator::sysid::{self, IdData, IdOptions, IdentificationReport, ModelStructure};
use estimator::{Problem, Solution};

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
            initial_position: None,
            identification_fraction: 0.7,
        }
    }
}

/// How to identify a vehicle model to store with a run (`PUT /runs/{id}/model` with
/// `{"identify": {…}}`). Every field is optional.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IdentifySpec {
    /// `"grey_box"` (default, 9 + 3·n_u parameters) or `"black_box"` (36 + 6·n_u + 18).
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
            rate_hz: p.rate_hz,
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
        rate_hz: spec.rate_hz,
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
    /// The model used (A, B at dt = 1/rate_hz).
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
    pub rate_hz: f64,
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
    pub range_spectrum: Option<preprocess::SpectralReport>,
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
            rate_hz: self.spec.rate_hz,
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
        let (noise, _) = noise_model(&self.spec, &[OutputRow::Depth], &y, &nominal, &self.measured_state, self.depth_noise_std)?;
        assemble(nominal, y, noise, self.spec.estimate_bias)
    }
}

fn rows_to_mat(rows: &[Vec<f64>]) -> Mat<f64> {
    let n = rows.len();
    let m = rows.first().map_or(0, |r| r.len());
    Mat::from_fn(n, m, |i, j| rows[i][j])
}

fn mat_to_rows(m: &Mat<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows()).map(|i| (0..m.ncols()).map(|j| m[(i, j)]).collect()).collect()
}

fn spec_err(field: &str, reason: impl Into<String>) -> RunError {
    RunError::new(format!("problem.{field}"), reason)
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
    if !(spec.rate_hz.is_finite() && spec.rate_hz > 0.0 && spec.rate_hz <= 100.0) {
        return Err(spec_err("rate_hz", "must be in (0, 100] Hz (the thesis used 2 to 6 Hz)"));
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

/// A required stream, or an error naming it.
fn need<'a>(s: &'a Option<super::model::Stream>, field: &str, why: &str) -> Result<&'a super::model::Stream, RunError> {
    let s = s.as_ref().ok_or_else(|| RunError::new(field, format!("missing: {why}")))?;
    if s.len() < 2 {
        return Err(RunError::new(format!("{field}.t"), format!("needs at least 2 samples ({why}), found {}", s.len())));
    }
    Ok(s)
}

fn pre_err(field: &str) -> impl Fn(preprocess::PreprocessError) -> RunError + '_ {
    move |e| RunError::new(field, e.to_string())
}

/// Resample every column of a stream to `targets` (flagging non-finite values first).
fn resample_stream(
    s: &super::model::Stream,
    field: &str,
    targets: &[f64],
    opts: &ResampleOptions,
    angles: &[usize],
) -> Result<Vec<Vec<f64>>, RunError> {
    (0..s.columns.len())
        .map(|j| {
            let mut c = s.column(j);
            preprocess::flag_non_finite(&mut c);
            if angles.contains(&j) {
                c = preprocess::unwrap_angles(&c);
            }
            preprocess::resample(&s.t, &c, targets, opts).map_err(pre_err(field))
        })
        .collect()
}

/// Build the problem `spec` asks for from `run`. Errors name the run field (or
/// `problem.<field>` for a bad spec) and the reason.
pub fn build_problem(run: &Run, spec: &ProblemSpec) -> Result<BuiltProblem, RunError> {
    run.validate()?;
    check_spec(spec)?;
    let wants_depth = spec.rows.contains(&OutputRow::Depth);

    // --- the streams the variant needs --------------------------------------------------------
    let dvl = need(&run.dvl_velocity, "dvl_velocity", "dead reckoning and the measured velocities need the DVL")?;
    let att = need(&run.attitude, "attitude", "dead reckoning needs the attitude")?;
    let inputs = need(&run.inputs, "inputs", "the nominal state needs the inputs")?;
    let expected_kind = match spec.input {
        InputChoice::Reference => super::model::InputKind::VelocityCommand,
        InputChoice::Control => super::model::InputKind::ThrusterCommand,
    };
    if run.input_kind != Some(expected_kind) {
        return Err(RunError::new(
            "input_kind",
            format!(
                "input = \"{}\" needs {} inputs, the run has {:?}",
                match spec.input {
                    InputChoice::Reference => "reference",
                    InputChoice::Control => "control",
                },
                match expected_kind {
                    super::model::InputKind::VelocityCommand => "velocity_command",
                    super::model::InputKind::ThrusterCommand => "thruster_command",
                },
                run.input_kind
            ),
        ));
    }
    let ranges = if wants_depth {
        let r = need(&run.ranges, "ranges", "the depth row is the beam range")?;
        if spec.range_beam >= r.columns.len() {
            return Err(spec_err("range_beam", format!("is {}, but `ranges` has {} columns", spec.range_beam, r.columns.len())));
        }
        Some(r)
    } else {
        None
    };
    let slam = if spec.variant == Variant::VisualSlam {
        Some(need(&run.positions, "positions", "the visual_slam variant measures x / y from the `positions` stream")?)
    } else {
        None
    };

    // --- common span and sample times ----------------------------------------------------------
    let mut spans: Vec<(&str, (f64, f64))> = vec![
        ("dvl_velocity", (dvl.t[0], *dvl.t.last().unwrap())),
        ("attitude", (att.t[0], *att.t.last().unwrap())),
        ("inputs", (inputs.t[0], *inputs.t.last().unwrap())),
    ];
    if let Some(r) = ranges {
        spans.push(("ranges", (r.t[0], *r.t.last().unwrap())));
    }
    if let Some(p) = slam {
        spans.push(("positions", (p.t[0], *p.t.last().unwrap())));
    }
    let span_list: Vec<(f64, f64)> = spans.iter().map(|s| s.1).collect();
    let latest_start = spans.iter().max_by(|a, b| a.1.0.total_cmp(&b.1.0)).unwrap();
    let earliest_end = spans.iter().min_by(|a, b| a.1.1.total_cmp(&b.1.1)).unwrap();
    let (c0, c1) = preprocess::common_span(&span_list).ok_or_else(|| {
        RunError::new(format!("{}.t", latest_start.0), "does not overlap in time with the other streams the problem needs")
    })?;
    let (mut t0, mut t1) = (c0, c1);
    if let Some(s) = spec.start_s {
        t0 = t0.max(s);
    }
    if let Some(e) = spec.end_s {
        t1 = t1.min(e);
    }
    // Which field to blame for a span that is too short: the user's window when it cut the
    // span, else the stream that ends first (or starts last).
    let blame = || -> String {
        if spec.end_s.is_some_and(|e| e < c1) {
            "problem.end_s".into()
        } else if spec.start_s.is_some_and(|s| s > c0) {
            "problem.start_s".into()
        } else if earliest_end.1.1 - earliest_end.1.0 <= latest_start.1.1 - latest_start.1.0 {
            format!("{}.t", earliest_end.0)
        } else {
            format!("{}.t", latest_start.0)
        }
    };
    if t1 < t0 {
        return Err(RunError::new(blame(), format!("the window [{t0}, {t1}] s is outside the streams' common span [{c0}, {c1}] s")));
    }
    let mut times = preprocess::uniform_times(t0, t1, spec.rate_hz).map_err(pre_err("problem.rate_hz"))?;
    if let Some(n) = spec.max_steps {
        times.truncate(n);
    }
    let n_t = times.len();
    if n_t < 3 {
        return Err(RunError::new(
            blame(),
            format!("the streams the problem needs overlap over [{t0:.3}, {t1:.3}] s: {n_t} samples at {} Hz, need at least 3", spec.rate_hz),
        ));
    }
    let opts = ResampleOptions { max_gap_s: spec.max_gap_s, ..ResampleOptions::new(spec.rate_hz) };

    // --- dead reckoning at the DVL's own rate -----------------------------------------------
    let dvl_rate = 1.0 / preprocess::median_interval(&dvl.t);
    let at_dvl = ResampleOptions { max_gap_s: spec.max_gap_s, ..ResampleOptions::new(dvl_rate) };
    let att_dvl = resample_stream(att, "attitude", &dvl.t, &at_dvl, &[0, 1, 2])?;
    let vel_body: Vec<[f64; 3]> = (0..dvl.len())
        .map(|k| {
            let mut v = [0.0; 3];
            for (j, vj) in v.iter_mut().enumerate() {
                *vj = dvl.values[k][j].filter(|x| x.is_finite()).unwrap_or(f64::NAN);
            }
            v
        })
        .collect();
    let att_rows: Vec<[f64; 3]> = (0..dvl.len()).map(|k| [att_dvl[0][k], att_dvl[1][k], att_dvl[2][k]]).collect();
    let depth_at = |t: &[f64]| -> Result<Option<Vec<f64>>, RunError> {
        match &run.depth {
            Some(d) if d.len() >= 2 => Ok(Some(resample_stream(d, "depth", t, &opts, &[])?.remove(0))),
            _ => Ok(None),
        }
    };
    let gt_pos_at = |t: &[f64], o: &ResampleOptions| -> Result<Option<Vec<Vec<f64>>>, RunError> {
        match run.ground_truth.as_ref().and_then(|g| g.position.as_ref()) {
            Some(p) if p.len() >= 2 && p.columns.len() >= 3 => Ok(Some(resample_stream(p, "ground_truth.position", t, o, &[])?)),
            _ => Ok(None),
        }
    };
    let initial = match spec.initial_position {
        Some(p) => p,
        None => {
            let t_first = [dvl.t[0]];
            let no_filter = ResampleOptions { anti_alias: false, ..at_dvl.clone() };
            let gt = gt_pos_at(&t_first, &no_filter)?.map(|c| [c[0][0], c[1][0], c[2][0]]);
            let from_slam = run.positions.as_ref().filter(|p| p.len() >= 2).map(|p| {
                let c = resample_stream(p, "positions", &t_first, &no_filter, &[]);
                c.map(|c| [c[0][0], c[1][0], c[2][0]])
            });
            match (gt, from_slam) {
                (Some(g), _) if g.iter().all(|v| v.is_finite()) => g,
                (_, Some(Ok(s))) if s.iter().all(|v| v.is_finite()) => s,
                _ => {
                    let z = match &run.depth {
                        Some(d) if d.len() >= 2 => {
                            let c = resample_stream(d, "depth", &t_first, &no_filter, &[])?;
                            if c[0][0].is_finite() { c[0][0] } else { 0.0 }
                        }
                        _ => 0.0,
                    };
                    [0.0, 0.0, z]
                }
            }
        }
    };
    let dr = preprocess::dead_reckon(&dvl.t, &vel_body, &att_rows, initial, spec.max_gap_s).map_err(pre_err("dvl_velocity"))?;
    let col = |v: &[[f64; 3]], j: usize| -> Vec<f64> { v.iter().map(|p| p[j]).collect() };
    let mut pos = Vec::with_capacity(3);
    let mut vel = Vec::with_capacity(3);
    for j in 0..3 {
        pos.push(preprocess::resample(&dvl.t, &col(&dr.positions, j), &times, &opts).map_err(pre_err("dvl_velocity"))?);
        vel.push(preprocess::resample(&dvl.t, &col(&dr.world_velocity, j), &times, &opts).map_err(pre_err("dvl_velocity"))?);
    }
    let dead_reckoned = Mat::from_fn(n_t, 3, |k, j| pos[j][k]);
    let depth_sensor = depth_at(&times)?;
    let measured_state = Mat::from_fn(n_t, 6, |k, j| match j {
        0..=1 => pos[j][k],
        2 => match &depth_sensor {
            Some(d) if d[k].is_finite() => match run.frame {
                super::model::Frame::Ned => d[k],
                super::model::Frame::Enu => -d[k],
            },
            _ => pos[2][k],
        },
        _ => vel[j - 3][k],
    });

    // --- inputs on the sample times -------------------------------------------------------
    let u_cols = resample_stream(inputs, "inputs", &times, &opts, &[])?;
    let n_u = u_cols.len();
    for k in 0..n_t {
        for (j, c) in u_cols.iter().enumerate() {
            if !c[k].is_finite() {
                return Err(RunError::new(
                    format!("inputs.values[{j}]"),
                    format!(
                        "missing at t = {:.3} s (column \"{}\"): the nominal state needs every input; choose a window without the gap (start_s / end_s)",
                        times[k], inputs.columns[j]
                    ),
                ));
            }
        }
    }
    let u = Mat::from_fn(n_t, n_u, |k, j| u_cols[j][k]);
    // The attitude at the sample times (the velocity frame of body-frame models).
    let att_cols = resample_stream(att, "attitude", &times, &opts, &[0, 1, 2])?;
    let sample_attitude: Vec<[f64; 3]> = (0..n_t).map(|k| [att_cols[0][k], att_cols[1][k], att_cols[2][k]]).collect();
    let attitude_gap = sample_attitude.iter().position(|a| !a.iter().all(|v| v.is_finite()));
    if (0..6).any(|j| !measured_state[(0, j)].is_finite()) {
        return Err(RunError::new(
            "dvl_velocity",
            format!("no valid velocity / attitude at the first sample time t = {:.3} s: the nominal state starts there", times[0]),
        ));
    }

    // --- the model -------------------------------------------------------------------------
    let dt = 1.0 / spec.rate_hz;
    let run_model_ok = |m: &VehicleModel| -> Result<(), RunError> {
        if m.states.len() != 6 {
            return Err(RunError::new("model.states", format!("must be the 6 states [x y z vx vy vz], found {}", m.states.len())));
        }
        if m.inputs.len() != n_u {
            return Err(RunError::new("model.inputs", format!("has {} inputs, the input stream has {n_u} columns", m.inputs.len())));
        }
        if (m.dt - dt).abs() > 1e-6 * dt {
            return Err(RunError::new("model.dt", format!("is {} s, the problem samples at {dt} s (rate_hz = {})", m.dt, spec.rate_hz)));
        }
        if let (sysid::VelocityFrame::Body, Some(k)) = (m.velocity_frame, attitude_gap) {
            return Err(RunError::new(
                "attitude",
                format!("missing at t = {:.3} s: the body-frame model needs the attitude at every sample time; choose a window without the gap (start_s / end_s)", times[k]),
            ));
        }
        Ok(())
    };
    let identify = |structure: ModelStructure| -> Result<(VehicleModel, IdentificationReport), RunError> {
        // The body frame when the attitude is known at every sample time, else the world frame
        // (the model's `source` says which, and why).
        let data = IdData { states: measured_state.clone(), inputs: u.clone(), dt, attitude: attitude_gap.is_none().then(|| sample_attitude.clone()) };
        let options = IdOptions { structure, ..IdOptions::default() };
        let needed = 2 * (structure.parameter_count(n_u) / 6 + 4);
        let (id, val) = if spec.identification_fraction < 1.0 && n_t >= 2 * needed {
            let (a, b) = data.split(spec.identification_fraction).map_err(|e| RunError::new("problem.identification_fraction", e.to_string()))?;
            (a, Some(b))
        } else {
            (data, None)
        };
        let m = sysid::identify(&id, val.as_ref(), &options).map_err(|e| RunError::new("problem.model", format!("identification failed: {e}")))?;
        let fit = |r: &sysid::FitReport| r.fit_percent.iter().map(|f| format!("{f:.1}")).collect::<Vec<_>>().join(", ");
        let source = format!(
            "identified from the run: {}, {} parameters, {}, fit % [x y z vx vy vz] identification [{}]{}",
            match structure {
                ModelStructure::GreyBox => "grey box",
                ModelStructure::BlackBox => "black box",
            },
            m.report.parameters,
            match attitude_gap {
                None => "body-frame velocities".to_string(),
                Some(k) => format!("world-frame velocities (the attitude is missing at t = {:.3} s)", times[k]),
            },
            fit(&m.report.identification),
            m.report.validation.as_ref().map(|v| format!(", validation [{}]", fit(v))).unwrap_or_default()
        );
        let vm = VehicleModel {
            states: sysid::STATE_NAMES.iter().map(|s| s.to_string()).collect(),
            inputs: inputs.columns.clone(),
            dt,
            A: mat_to_rows(&m.A),
            B: mat_to_rows(&m.B),
            source: Some(source),
            velocity_frame: m.velocity_frame,
        };
        Ok((vm, m.report))
    };
    let (model, identification) = match spec.model {
        ModelChoice::Run => {
            let m = run.model.as_ref().ok_or_else(|| {
                RunError::new("model", "the run has no model; use \"model\": {\"identify\": \"grey_box\"} (or \"black_box\")")
            })?;
            run_model_ok(m)?;
            (m.clone(), None)
        }
        ModelChoice::Auto => match &run.model {
            Some(m) if run_model_ok(m).is_ok() => (m.clone(), None),
            _ => {
                let (m, r) = identify(ModelStructure::GreyBox)?;
                (m, Some(r))
            }
        },
        ModelChoice::Identify(s) => {
            let (m, r) = identify(s)?;
            (m, Some(r))
        }
    };
    let A = rows_to_mat(&model.A);
    let B = rows_to_mat(&model.B);

    // --- nominal state ------------------------------------------------------------------------
    let x0: Vec<f64> = (0..6).map(|j| measured_state[(0, j)]).collect();
    let nominal = match model.velocity_frame {
        sysid::VelocityFrame::World => sysid::simulate(&A, &B, &x0, &u),
        sysid::VelocityFrame::Body => sysid::simulate_in_frame(&A, &B, &x0, &u, Some(&sample_attitude)),
    };
    if (0..n_t).any(|k| (0..6).any(|j| !nominal[(k, j)].is_finite())) {
        return Err(RunError::new("model", "the model's simulation overflows over the horizon (unstable A); use a shorter window"));
    }

    // --- measurements -----------------------------------------------------------------------
    let xy_source: [Vec<f64>; 2] = match slam {
        Some(p) => {
            let c = resample_stream(p, "positions", &times, &opts, &[])?;
            [c[0].clone(), c[1].clone()]
        }
        None => [pos[0].clone(), pos[1].clone()],
    };
    let mut range_spectrum = None;
    let mut depth_noise_std = None;
    let (range_raw, depth_offset, depth_measurement) = match ranges {
        Some(r) => {
            let mut c = r.column(spec.range_beam);
            preprocess::flag_ranges(&mut c, spec.max_range_m);
            range_spectrum = spectrum_in_window(&r.t, &c, times[0], *times.last().unwrap());
            let res = preprocess::resample(&r.t, &c, &times, &opts).map_err(pre_err("ranges"))?;
            depth_noise_std = native_rate_noise_std(&r.t, &c, &times, &opts);
            let offset = res.iter().copied().find(|v| v.is_finite()).ok_or_else(|| {
                RunError::new(format!("ranges.values[{}]", spec.range_beam), "no valid range (all ≤ 0, above max_range_m or missing) in the window")
            })?;
            let dm: Vec<f64> = res.iter().map(|v| v - offset).collect();
            (Some(res), Some(offset), Some(dm))
        }
        None => (None, None, None),
    };
    let rows: Vec<OutputRow> = match spec.variant {
        Variant::TwoStage => spec.rows.iter().copied().filter(|r| *r != OutputRow::Depth).collect(),
        _ => spec.rows.clone(),
    };
    let row_values = |r: OutputRow| -> &Vec<f64> {
        match r {
            OutputRow::X => &xy_source[0],
            OutputRow::Y => &xy_source[1],
            OutputRow::Depth => depth_measurement.as_ref().unwrap(),
        }
    };
    let y = Mat::from_fn(n_t, rows.len(), |k, i| row_values(rows[i])[k]);
    for (i, r) in rows.iter().enumerate() {
        if (0..n_t).all(|k| !y[(k, i)].is_finite()) {
            return Err(RunError::new(
                match r {
                    OutputRow::X | OutputRow::Y if slam.is_some() => "positions",
                    OutputRow::X | OutputRow::Y => "dvl_velocity",
                    OutputRow::Depth => "ranges",
                },
                format!("no valid measurement for row \"{}\" in the window", r.name()),
            ));
        }
    }

    // --- ground truth --------------------------------------------------------------------------
    let gt_pos = gt_pos_at(&times, &opts)?;
    let gt_range = match (run.ground_truth.as_ref().and_then(|g| g.ranges.as_ref()), ranges) {
        (Some(gr), Some(_)) if gr.len() >= 2 && spec.range_beam < gr.columns.len() => {
            let mut c = gr.column(spec.range_beam);
            preprocess::flag_ranges(&mut c, spec.max_range_m);
            Some(preprocess::resample(&gr.t, &c, &times, &opts).map_err(pre_err("ground_truth.ranges"))?)
        }
        _ => None,
    };
    let ground_truth = if gt_pos.is_some() || gt_range.is_some() {
        let position = Mat::from_fn(n_t, 3, |k, j| gt_pos.as_ref().map_or(f64::NAN, |p| p[j][k]));
        let range = gt_range.clone().unwrap_or_else(|| vec![f64::NAN; n_t]);
        let outputs = Mat::from_fn(n_t, rows.len(), |k, i| match rows[i] {
            OutputRow::X => position[(k, 0)],
            OutputRow::Y => position[(k, 1)],
            OutputRow::Depth => range[k] - depth_offset.unwrap_or(0.0),
        });
        Some(GroundTruthOutputs { outputs, position, range })
    } else {
        None
    };

    // --- noise, prior, problem -------------------------------------------------------------
    let (noise, noise_note) = noise_model(spec, &rows, &y, &nominal, &measured_state, depth_noise_std)?;
    let problem = assemble(nominal, y, noise, spec.estimate_bias)?;

    // --- the sonar-SLAM baseline's input (NED) ------------------------------------------------
    let vb = resample_stream(dvl, "dvl_velocity", &times, &opts, &[])?;
    let at = resample_stream(att, "attitude", &times, &opts, &[0, 1, 2])?;
    let to_ned = |p: [f64; 3]| match run.frame {
        super::model::Frame::Ned => p,
        super::model::Frame::Enu => preprocess::enu_to_ned(p),
    };
    let (velocity_body, attitude) = match run.frame {
        super::model::Frame::Ned => (Mat::from_fn(n_t, 3, |k, j| vb[j][k]), Mat::from_fn(n_t, 3, |k, j| at[j][k])),
        super::model::Frame::Enu => {
            // FLU body in ENU → FRD body in NED.
            let v = Mat::from_fn(n_t, 3, |k, j| if j == 0 { vb[0][k] } else { -vb[j][k] });
            let a: Vec<[f64; 3]> = (0..n_t).map(|k| preprocess::attitude_enu_to_ned([at[0][k], at[1][k], at[2][k]])).collect();
            (v, Mat::from_fn(n_t, 3, |k, j| a[k][j]))
        }
    };
    let navigation = Navigation {
        time: times.clone(),
        body_velocity: velocity_body,
        attitude,
        depth: depth_sensor.map(|d| match run.frame {
            super::model::Frame::Ned => d,
            super::model::Frame::Enu => d.iter().map(|v| -v).collect(),
        }),
        ranges: range_raw.unwrap_or_else(|| vec![f64::NAN; n_t]),
        initial_position: to_ned([dead_reckoned[(0, 0)], dead_reckoned[(0, 1)], dead_reckoned[(0, 2)]]),
    };

    Ok(BuiltProblem {
        problem,
        times,
        row_names: rows.iter().map(|r| r.name().to_string()).collect(),
        rows,
        dead_reckoned,
        measured_state,
        attitude: sample_attitude,
        inputs: u,
        depth_measurement,
        depth_offset,
        ground_truth,
        model,
        identification,
        navigation,
        noise_note,
        range_spectrum,
        depth_noise_std,
        spec: spec.clone(),
    })
}

/// The spectral check of a signal restricted to [t0, t1] (see [`BuiltProblem::range_spectrum`]).
fn spectrum_in_window(t: &[f64], v: &[f64], t0: f64, t1: f64) -> Option<preprocess::SpectralReport> {
    let idx: Vec<usize> = (0..t.len()).filter(|&k| t[k] >= t0 && t[k] <= t1).collect();
    let (a, b) = (*idx.first()?, *idx.last()? + 1);
    let (s, e) = preprocess::longest_valid_run(&v[a..b]);
    let (s, e) = (a + s, a + e);
    let s = s.max(e.saturating_sub(8192));
    if e - s < 16 {
        return None;
    }
    let rate = 1.0 / preprocess::median_interval(&t[s..e]);
    preprocess::spectral_check(&v[s..e], rate, 0.99, preprocess::Detrend::Linear).ok()
}

/// The noise scales and prior of a problem.
struct NoiseModel {
    measurement_var: Vec<f64>,
    state: StateCovariance,
    prior: Prior,
}

fn assemble(nominal: Mat<f64>, y: Mat<f64>, noise: NoiseModel, estimate_bias: bool) -> Result<Problem, RunError> {
    let n_y = y.ncols();
    let sv = Mat::from_fn(n_y, n_y, |i, j| if i == j { noise.measurement_var[i] } else { 0.0 });
    Problem::new(
        nominal,
        y,
        MeasurementNoise::Blocks(PerStep::Constant(sv)),
        noise.state,
        noise.prior,
        estimate_bias,
        SdpScaling::default(),
    )
    .map_err(|e| RunError::new(format!("problem.{}", e.field()), e.to_string()))
}

fn diag(v: &[f64]) -> Mat<f64> {
    Mat::from_fn(v.len(), v.len(), |i, j| if i == j { v[i] } else { 0.0 })
}

/// Robust noise level of a signal from the residual of a local quadratic fit (7-point
/// Savitzky–Golay, weights (−2, 3, 6, 7, 6, 3, −2)/21): for white noise of std σ that residual
/// has variance σ²·2/3, so σ̂ = 1.4826·median|r|·√(3/2). NaN when fewer than 5 full windows.
pub fn smooth_fit_noise_std(y: &[f64]) -> f64 {
    const W: [f64; 7] = [-2.0, 3.0, 6.0, 7.0, 6.0, 3.0, -2.0];
    let mut r: Vec<f64> = Vec::new();
    for k in 3..y.len().saturating_sub(3) {
        let win = &y[k - 3..=k + 3];
        if win.iter().all(|v| v.is_finite()) {
            let fit: f64 = win.iter().zip(W.iter()).map(|(v, w)| v * w).sum::<f64>() / 21.0;
            r.push((y[k] - fit).abs());
        }
    }
    if r.len() < 5 {
        return f64::NAN;
    }
    r.sort_by(|a, b| a.total_cmp(b));
    let med = if r.len() % 2 == 1 { r[r.len() / 2] } else { 0.5 * (r[r.len() / 2 - 1] + r[r.len() / 2]) };
    1.4826 * med * 1.5f64.sqrt()
}

/// The noise std of a stream (NaN = missing) after resampling to `targets`: the 7-point
/// local-fit estimate ([`smooth_fit_noise_std`]) on the samples inside the targets' span, at the
/// stream's own rate, times the resampling chain's white-noise gain. Why at the stream's rate:
/// at 2 Hz and 1 m/s a 7-point fit spans 3 m of seabed and takes relief for noise (σ_v came out
/// at 0.18–0.20 m on noise-free rough simulated seabeds); at the beam's 6.7 Hz it spans 0.9 m.
/// `None` when either factor is not finite.
fn native_rate_noise_std(t: &[f64], values: &[f64], targets: &[f64], opts: &ResampleOptions) -> Option<f64> {
    let (t0, t1) = (*targets.first()?, *targets.last()?);
    let inside: Vec<f64> = t.iter().zip(values).filter(|(ti, _)| **ti >= t0 && **ti <= t1).map(|(_, v)| *v).collect();
    let native = smooth_fit_noise_std(&inside);
    // 8 draws: the gain's Monte Carlo error is about 1/√(16·n_T), under 3 % from 50 steps on.
    let gain = preprocess::resample_noise_gain(t, values, targets, opts, 8, 0x5eab_ed).ok()?;
    let s = native * gain;
    s.is_finite().then_some(s)
}

/// Measurement-noise floor (m): below the resolution of a beam range.
const SIGMA_V_FLOOR: f64 = 1e-3;

fn noise_model(
    spec: &ProblemSpec,
    rows: &[OutputRow],
    y: &Mat<f64>,
    nominal: &Mat<f64>,
    measured: &Mat<f64>,
    depth_noise_std: Option<f64>,
) -> Result<(NoiseModel, String), RunError> {
    let (n_t, n_y, n_x) = (y.nrows(), y.ncols(), 6);
    let n_theta = n_y * n_x;
    let col = |i: usize| -> Vec<f64> { (0..n_t).map(|k| y[(k, i)]).collect() };
    let user_sv = spec.measurement_std.as_ref().map(|s| {
        rows.iter()
            .map(|r| s[spec.rows.iter().position(|q| q == r).unwrap()])
            .map(|v| v * v)
            .collect::<Vec<f64>>()
    });
    let user_sx = spec.state_std.as_ref().map(|s| {
        StateCovariance::Independent { blocks: PerStep::Constant(diag(&s.iter().map(|v| v * v).collect::<Vec<_>>())) }
    });
    let mut note = String::new();
    let model = match spec.noise {
        NoisePreset::Thesis => {
            let sv = user_sv.unwrap_or_else(|| vec![1e-4; n_y]);
            let state = user_sx.unwrap_or_else(|| StateCovariance::Independent { blocks: PerStep::Constant(diag(&[5.0; 6])) });
            let ones = vec![1.0; n_theta];
            let prior = Prior::random_walk(n_t, &ones, &vec![0.0; n_theta], diag(&ones), diag(&ones));
            note.push_str(
                "thesis settings: independent Sigma_x = 5 I per step, sigma_v = 0.01 (Sigma_v = 1e-4), random-walk prior \
                 Sigma_eta = I, Sigma_theta0 = I, prior C = [1 ... 1]; method note section 8: these let the model explain the \
                 data as state deviation, expect reconstructions far from the truth",
            );
            NoiseModel { measurement_var: sv, state, prior }
        }
        NoisePreset::Data => {
            // σ_v per row from a smooth fit's residual.
            let sv: Vec<f64> = match user_sv {
                Some(v) => v,
                None => (0..n_y)
                    .map(|i| {
                        let s = match (rows[i], depth_noise_std) {
                            (OutputRow::Depth, Some(s)) => s,
                            _ => smooth_fit_noise_std(&col(i)),
                        };
                        let s = if s.is_finite() { s.max(SIGMA_V_FLOOR) } else { SIGMA_V_FLOOR };
                        s * s
                    })
                    .collect(),
            };
            // Σ_x: Cov(x_k − x̄_k) estimated from this run, the mean squared deviation of the
            // measured state from the nominal (free-run) state, per state, as independent blocks.
            let mut sx = [0.0f64; 6];
            let mut cnt = [0usize; 6];
            for k in 0..n_t {
                for j in 0..6 {
                    let d = measured[(k, j)] - nominal[(k, j)];
                    if d.is_finite() {
                        sx[j] += d * d;
                        cnt[j] += 1;
                    }
                }
            }
            let sx: Vec<f64> = (0..6).map(|j| if cnt[j] > 0 { (sx[j] / cnt[j] as f64).max(1e-8) } else { 1e-4 }).collect();
            let state = match user_sx {
                Some(s) => s,
                None => StateCovariance::Independent { blocks: PerStep::Constant(diag(&sx)) },
            };
            // Prior: the least-squares constant map per row, with scales matched to the misfit.
            let scale: Vec<f64> = (0..n_x)
                .map(|j| ((0..n_t).map(|k| nominal[(k, j)].powi(2)).sum::<f64>() / n_t as f64).sqrt().max(1e-3))
                .collect();
            let mut mean0 = vec![0.0; n_theta];
            let mut cov0 = vec![0.0; n_theta];
            let mut step = vec![0.0; n_theta];
            let mut parts = Vec::new();
            for i in 0..n_y {
                let c = constant_map(&col(i), nominal, rows[i]);
                let mis: Vec<f64> = (0..n_t)
                    .map(|k| y[(k, i)] - (0..n_x).map(|j| c[j] * nominal[(k, j)]).sum::<f64>())
                    .collect();
                let fin: Vec<f64> = mis.iter().copied().filter(|v| v.is_finite()).collect();
                let sd = std_dev(&fin).max(sv[i].sqrt());
                let diffs: Vec<f64> = mis.windows(2).filter(|w| w[0].is_finite() && w[1].is_finite()).map(|w| w[1] - w[0]).collect();
                let sd_step = std_dev(&diffs).max(0.1 * sv[i].sqrt());
                for j in 0..n_x {
                    mean0[i * n_x + j] = c[j];
                    cov0[i * n_x + j] = (sd / scale[j]).powi(2);
                    step[i * n_x + j] = (sd_step / scale[j]).powi(2) / n_x as f64;
                }
                parts.push(format!("{}: sigma_v = {:.3e}, misfit std {:.3e}, step std {:.3e}", rows[i].name(), sv[i].sqrt(), sd, sd_step));
            }
            let prior = Prior::random_walk(n_t, &mean0, &vec![0.0; n_theta], diag(&cov0), diag(&step));
            note.push_str(&format!(
                "from the data: sigma_v per row from the residual of a 7-point local quadratic fit (floor {SIGMA_V_FLOOR} m; \
                 for depth on the beam at its own rate, times the resampling's noise gain); \
                 {}; random-walk prior centred on the least-squares constant output map, Sigma_theta0 and Sigma_eta scaled to \
                 the misfit of that map and to its step-to-step change. {}",
                if spec.state_std.is_some() {
                    "independent Sigma_x = diag(state_std^2) as given".to_string()
                } else {
                    format!(
                        "independent Sigma_x = diag({}) per step, the mean squared deviation of the measured state from the nominal state on this run",
                        sx.iter().map(|v| format!("{v:.2e}")).collect::<Vec<_>>().join(", ")
                    )
                },
                parts.join("; ")
            ));
            NoiseModel { measurement_var: sv, state, prior }
        }
    };
    Ok((model, note))
}

fn std_dev(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
}

/// The constant output map c minimising Σ_k (y_k − c·x̄_k)² + ε‖D(c − c_0)‖² over the observed
/// steps, with c_0 the row's natural map (e_x, e_y, 0 for depth) and a tiny ridge ε relative to
/// the regressors' scale (it only decides directions the nominal state does not excite).
fn constant_map(y: &[f64], nominal: &Mat<f64>, row: OutputRow) -> Vec<f64> {
    use faer::linalg::solvers::Solve;
    let n_x = nominal.ncols();
    let mut c0 = vec![0.0; n_x];
    match row {
        OutputRow::X => c0[0] = 1.0,
        OutputRow::Y => c0[1] = 1.0,
        OutputRow::Depth => {}
    }
    let obs: Vec<usize> = (0..y.len()).filter(|&k| y[k].is_finite()).collect();
    if obs.len() < 2 {
        return c0;
    }
    let mut g = Mat::<f64>::zeros(n_x, n_x);
    let mut b = Mat::<f64>::zeros(n_x, 1);
    for &k in &obs {
        for a in 0..n_x {
            b[(a, 0)] += nominal[(k, a)] * y[k];
            for c in 0..n_x {
                g[(a, c)] += nominal[(k, a)] * nominal[(k, c)];
            }
        }
    }
    let tr = (0..n_x).map(|a| g[(a, a)]).sum::<f64>() / n_x as f64;
    let eps = 1e-8 * tr.max(1e-12);
    for a in 0..n_x {
        g[(a, a)] += eps;
        b[(a, 0)] += eps * c0[a];
    }
    let sol = g.partial_piv_lu().solve(&b);
    let c: Vec<f64> = (0..n_x).map(|a| sol[(a, 0)]).collect();
    if c.iter().all(|v| v.is_finite()) { c } else { c0 }
}

/// Re-export for callers that hold a first-stage [`Solution`]: the two-stage variant's second
/// stage on `solution.predicted` (the thesis' reconstruction C_k x̄_k).
pub fn depth_stage_from_solution(built: &BuiltProblem, solution: &Solution) -> Result<Problem, RunError> {
    built.depth_stage(&solution.predicted)
}
