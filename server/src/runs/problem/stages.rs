//! The stages of [`super::build_problem`], in data-path order:
//!
//! 1. [`select_streams`]: the streams the variant needs (and the checks on them);
//! 2. [`sample_times`]: the common span, the window, the sample times (the depth beam's own
//!    time stamps by default, or a uniform grid at `rate_hz`) and the model grid;
//! 3. [`dead_reckon`], [`measured_state`]: the measured state on any set of times;
//! 4. [`inputs_at`], [`vehicle_model`], [`nominal_state`]: the model on the model grid and the
//!    nominal state x̄ brought to the sample times;
//! 5. [`measurements`]: the output rows y;
//! 6. [`ground_truth`]: the truth at the sample times, when the run has it;
//! 7. (noise scales and prior: [`super::noise`]), then the problem;
//! 8. [`navigation_input`]: the sonar-SLAM baseline's input on the same samples.

#![allow(non_snake_case)]

use faer::Mat;

use estimator::baselines::sonar_slam::Navigation;
use estimator::preprocess::{self, ResampleOptions};
use estimator::sysid::{self, IdData, IdOptions, IdentificationReport, ModelStructure};

use super::{GroundTruthOutputs, InputChoice, ModelChoice, OutputRow, ProblemSpec, Sampling, Variant};
use crate::runs::model::{Frame, InputKind, Run, RunError, Stream, VehicleModel};

/// A required stream, or an error naming it.
fn need<'a>(s: &'a Option<Stream>, field: &str, why: &str) -> Result<&'a Stream, RunError> {
    let s = s.as_ref().ok_or_else(|| RunError::new(field, format!("missing: {why}")))?;
    if s.len() < 2 {
        return Err(RunError::new(format!("{field}.t"), format!("needs at least 2 samples ({why}), found {}", s.len())));
    }
    Ok(s)
}

pub(super) fn pre_err(field: &str) -> impl Fn(preprocess::PreprocessError) -> RunError + '_ {
    move |e| RunError::new(field, e.to_string())
}

pub(super) fn spec_err(field: &str, reason: impl Into<String>) -> RunError {
    RunError::new(format!("problem.{field}"), reason)
}

/// Resample every column of a stream to `targets` (flagging non-finite values first).
pub(super) fn resample_stream(s: &Stream, field: &str, targets: &[f64], opts: &ResampleOptions, angles: &[usize]) -> Result<Vec<Vec<f64>>, RunError> {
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

// --- 1. streams ------------------------------------------------------------------------------

/// The streams a problem reads.
pub(super) struct Streams<'a> {
    pub dvl: &'a Stream,
    pub att: &'a Stream,
    pub inputs: &'a Stream,
    /// The `ranges` stream (when the depth row is asked for).
    pub ranges: Option<&'a Stream>,
    /// The `positions` stream (variant `visual_slam`).
    pub slam: Option<&'a Stream>,
}

/// Stage 1: the streams the variant needs, with the input kind and the beam checked.
pub(super) fn select_streams<'a>(run: &'a Run, spec: &ProblemSpec) -> Result<Streams<'a>, RunError> {
    let dvl = need(&run.dvl_velocity, "dvl_velocity", "dead reckoning and the measured velocities need the DVL")?;
    let att = need(&run.attitude, "attitude", "dead reckoning needs the attitude")?;
    let inputs = need(&run.inputs, "inputs", "the nominal state needs the inputs")?;
    let expected_kind = match spec.input {
        InputChoice::Reference => InputKind::VelocityCommand,
        InputChoice::Control => InputKind::ThrusterCommand,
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
                    InputKind::VelocityCommand => "velocity_command",
                    InputKind::ThrusterCommand => "thruster_command",
                },
                run.input_kind
            ),
        ));
    }
    let ranges = if spec.rows.contains(&OutputRow::Depth) {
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
    Ok(Streams { dvl, att, inputs, ranges, slam })
}

// --- 2. times --------------------------------------------------------------------------------

/// The problem's sample times and the model grid.
#[derive(Clone, Debug)]
pub(super) struct Times {
    /// Sample times of the problem, s on the run's clock.
    pub times: Vec<f64>,
    /// How the streams are brought to `times` (no low-pass with recorded sampling).
    pub opts: ResampleOptions,
    /// The model grid: uniform at the model's rate, where the model is identified and the
    /// nominal state simulated (the sample times themselves with uniform sampling).
    pub model_times: Vec<f64>,
    /// How the streams are brought to the model grid (anti-aliased when decimating).
    pub model_opts: ResampleOptions,
    pub sampling: Sampling,
}

impl Times {
    /// The model grid is the sample times (uniform sampling).
    pub fn model_grid_is_sampling(&self) -> bool {
        matches!(self.sampling, Sampling::Uniform { .. })
    }
}

/// The model's rate: `rate_hz` when the problem samples uniformly, else `model_rate_hz`.
pub(super) fn model_rate(spec: &ProblemSpec) -> f64 {
    spec.rate_hz.unwrap_or(spec.model_rate_hz)
}

/// Stage 2: the common span of the streams, cut to the window, and the sample times on it: the
/// time stamps of the primary stream (the `ranges` with a depth row, else the `positions` of
/// `visual_slam`, else the DVL's) inside the model grid's span, or with `rate_hz` a uniform grid.
pub(super) fn sample_times(s: &Streams, spec: &ProblemSpec) -> Result<Times, RunError> {
    let mut spans: Vec<(&str, (f64, f64))> = vec![
        ("dvl_velocity", (s.dvl.t[0], *s.dvl.t.last().unwrap())),
        ("attitude", (s.att.t[0], *s.att.t.last().unwrap())),
        ("inputs", (s.inputs.t[0], *s.inputs.t.last().unwrap())),
    ];
    if let Some(r) = s.ranges {
        spans.push(("ranges", (r.t[0], *r.t.last().unwrap())));
    }
    if let Some(p) = s.slam {
        spans.push(("positions", (p.t[0], *p.t.last().unwrap())));
    }
    let span_list: Vec<(f64, f64)> = spans.iter().map(|s| s.1).collect();
    let latest_start = spans.iter().max_by(|a, b| a.1.0.total_cmp(&b.1.0)).unwrap();
    let earliest_end = spans.iter().min_by(|a, b| a.1.1.total_cmp(&b.1.1)).unwrap();
    let (c0, c1) = preprocess::common_span(&span_list).ok_or_else(|| {
        RunError::new(format!("{}.t", latest_start.0), "does not overlap in time with the other streams the problem needs")
    })?;
    let (mut t0, mut t1) = (c0, c1);
    if let Some(st) = spec.start_s {
        t0 = t0.max(st);
    }
    if let Some(e) = spec.end_s {
        t1 = t1.min(e);
    }
    // Which field to blame for a span that is too short: the user's window when it cut the
    // span, else the stream that ends first (or starts last).
    let blame = || -> String {
        if spec.end_s.is_some_and(|e| e < c1) {
            "problem.end_s".into()
        } else if spec.start_s.is_some_and(|st| st > c0) {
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
    let rate_field = if spec.rate_hz.is_some() { "problem.rate_hz" } else { "problem.model_rate_hz" };
    let m_rate = model_rate(spec);
    let mut model_times = preprocess::uniform_times(t0, t1, m_rate).map_err(pre_err(rate_field))?;
    let model_opts = ResampleOptions { max_gap_s: spec.max_gap_s, ..ResampleOptions::new(m_rate) };
    let too_few = |n: usize, what: &str| {
        RunError::new(blame(), format!("the streams the problem needs overlap over [{t0:.3}, {t1:.3}] s: {n} {what}, need at least 3"))
    };
    match spec.rate_hz {
        Some(rate) => {
            if let Some(n) = spec.max_steps {
                model_times.truncate(n);
            }
            if model_times.len() < 3 {
                return Err(too_few(model_times.len(), &format!("samples at {rate} Hz")));
            }
            Ok(Times { times: model_times.clone(), opts: model_opts.clone(), model_times, model_opts, sampling: Sampling::Uniform { rate_hz: rate } })
        }
        None => {
            if model_times.len() < 3 {
                return Err(too_few(model_times.len(), &format!("model steps at model_rate_hz = {m_rate} Hz")));
            }
            let (stream, name) = match (s.ranges, s.slam) {
                (Some(r), _) => (r, "ranges"),
                (None, Some(p)) => (p, "positions"),
                _ => (s.dvl, "dvl_velocity"),
            };
            let (g0, g1) = (model_times[0], *model_times.last().unwrap());
            let mut times: Vec<f64> = stream.t.iter().copied().filter(|t| *t >= g0 && *t <= g1).collect();
            if let Some(n) = spec.max_steps {
                times.truncate(n);
            }
            if times.len() < 3 {
                return Err(too_few(times.len(), &format!("samples of `{name}`")));
            }
            // The model grid up to the first point at or after the last sample.
            let last = *times.last().unwrap();
            let end = model_times.iter().position(|t| *t >= last).unwrap_or(model_times.len() - 1);
            model_times.truncate((end + 1).max(3).min(model_times.len()));
            let median_rate_hz = 1.0 / preprocess::median_interval(&times);
            let opts = ResampleOptions { max_gap_s: spec.max_gap_s, anti_alias: false, ..ResampleOptions::new(median_rate_hz) };
            Ok(Times { times, opts, model_times, model_opts, sampling: Sampling::Recorded { stream: name.to_string(), median_rate_hz } })
        }
    }
}

// --- 3. measured state -------------------------------------------------------------------------

/// Dead reckoning at the DVL's own rate.
pub(super) struct DeadReckoned {
    pub t: Vec<f64>,
    pub positions: Vec<[f64; 3]>,
    pub world_velocity: Vec<[f64; 3]>,
}

/// Stage 3a: p_{k+1} = p_k + R_k v_k Δt at the DVL's own rate, from the initial position
/// (`initial_position`, else the ground truth, the first `positions` sample, the origin with
/// the depth sensor's z).
pub(super) fn dead_reckon(run: &Run, s: &Streams, spec: &ProblemSpec) -> Result<DeadReckoned, RunError> {
    let dvl = s.dvl;
    let dvl_rate = 1.0 / preprocess::median_interval(&dvl.t);
    let at_dvl = ResampleOptions { max_gap_s: spec.max_gap_s, ..ResampleOptions::new(dvl_rate) };
    let att_dvl = resample_stream(s.att, "attitude", &dvl.t, &at_dvl, &[0, 1, 2])?;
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
    let initial = match spec.initial_position {
        Some(p) => p,
        None => {
            let t_first = [dvl.t[0]];
            let no_filter = ResampleOptions { anti_alias: false, ..at_dvl.clone() };
            let gt = ground_truth_position(run, &t_first, &no_filter)?.map(|c| [c[0][0], c[1][0], c[2][0]]);
            let from_slam = run.positions.as_ref().filter(|p| p.len() >= 2).map(|p| {
                let c = resample_stream(p, "positions", &t_first, &no_filter, &[]);
                c.map(|c| [c[0][0], c[1][0], c[2][0]])
            });
            match (gt, from_slam) {
                (Some(g), _) if g.iter().all(|v| v.is_finite()) => g,
                (_, Some(Ok(sl))) if sl.iter().all(|v| v.is_finite()) => sl,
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
    Ok(DeadReckoned { t: dvl.t.clone(), positions: dr.positions, world_velocity: dr.world_velocity })
}

fn ground_truth_position(run: &Run, t: &[f64], o: &ResampleOptions) -> Result<Option<Vec<Vec<f64>>>, RunError> {
    match run.ground_truth.as_ref().and_then(|g| g.position.as_ref()) {
        Some(p) if p.len() >= 2 && p.columns.len() >= 3 => Ok(Some(resample_stream(p, "ground_truth.position", t, o, &[])?)),
        _ => Ok(None),
    }
}

/// The measured state on a set of times.
#[derive(Clone, Debug)]
pub(super) struct Measured {
    /// Dead-reckoned positions, per coordinate.
    pub pos: [Vec<f64>; 3],
    /// Dead-reckoned positions, n × 3.
    pub dead_reckoned: Mat<f64>,
    /// The depth sensor (as recorded, the run's frame), when there is one.
    pub depth_sensor: Option<Vec<f64>>,
    /// [x y z vx vy vz]: positions (z from the depth sensor where valid), world velocities R_k v_k.
    pub state: Mat<f64>,
    /// [roll, pitch, yaw], NaN where missing.
    pub attitude: Vec<[f64; 3]>,
}

/// Stage 3b: the measured state at `targets` (each stream brought there with `opts`).
pub(super) fn measured_state(run: &Run, s: &Streams, dr: &DeadReckoned, targets: &[f64], opts: &ResampleOptions) -> Result<Measured, RunError> {
    let n = targets.len();
    let col = |v: &[[f64; 3]], j: usize| -> Vec<f64> { v.iter().map(|p| p[j]).collect() };
    let mut pos: [Vec<f64>; 3] = Default::default();
    let mut vel: [Vec<f64>; 3] = Default::default();
    for j in 0..3 {
        pos[j] = preprocess::resample(&dr.t, &col(&dr.positions, j), targets, opts).map_err(pre_err("dvl_velocity"))?;
        vel[j] = preprocess::resample(&dr.t, &col(&dr.world_velocity, j), targets, opts).map_err(pre_err("dvl_velocity"))?;
    }
    let depth_sensor = match &run.depth {
        Some(d) if d.len() >= 2 => Some(resample_stream(d, "depth", targets, opts, &[])?.remove(0)),
        _ => None,
    };
    let state = Mat::from_fn(n, 6, |k, j| match j {
        0..=1 => pos[j][k],
        2 => match &depth_sensor {
            Some(d) if d[k].is_finite() => match run.frame {
                Frame::Ned => d[k],
                Frame::Enu => -d[k],
            },
            _ => pos[2][k],
        },
        _ => vel[j - 3][k],
    });
    let att = resample_stream(s.att, "attitude", targets, opts, &[0, 1, 2])?;
    let attitude = (0..n).map(|k| [att[0][k], att[1][k], att[2][k]]).collect();
    Ok(Measured { dead_reckoned: Mat::from_fn(n, 3, |k, j| pos[j][k]), pos, depth_sensor, state, attitude })
}

// --- 4. model and nominal state ----------------------------------------------------------------

/// Stage 4a: the inputs at `targets`, n × n_u; with `require` every value must be valid (the
/// nominal state needs every input on the model grid).
pub(super) fn inputs_at(s: &Streams, targets: &[f64], opts: &ResampleOptions, require: bool) -> Result<Mat<f64>, RunError> {
    let u_cols = resample_stream(s.inputs, "inputs", targets, opts, &[])?;
    if require {
        for (k, t) in targets.iter().enumerate() {
            for (j, c) in u_cols.iter().enumerate() {
                if !c[k].is_finite() {
                    return Err(RunError::new(
                        format!("inputs.values[{j}]"),
                        format!(
                            "missing at t = {t:.3} s (column \"{}\"): the nominal state needs every input; choose a window without the gap (start_s / end_s)",
                            s.inputs.columns[j]
                        ),
                    ));
                }
            }
        }
    }
    Ok(Mat::from_fn(targets.len(), u_cols.len(), |k, j| u_cols[j][k]))
}

/// Stage 4b: the vehicle model at dt = 1 / model rate: the run's (auto / run) or identified on
/// the model grid from the measured state and inputs there.
pub(super) fn vehicle_model(
    run: &Run,
    s: &Streams,
    spec: &ProblemSpec,
    model_times: &[f64],
    grid: &Measured,
    u: &Mat<f64>,
) -> Result<(VehicleModel, Option<IdentificationReport>), RunError> {
    let rate = model_rate(spec);
    let dt = 1.0 / rate;
    let n_u = u.ncols();
    let n_t = model_times.len();
    let attitude_gap = grid.attitude.iter().position(|a| !a.iter().all(|v| v.is_finite()));
    let rate_name = if spec.rate_hz.is_some() { "rate_hz" } else { "model_rate_hz" };
    let run_model_ok = |m: &VehicleModel| -> Result<(), RunError> {
        if m.states.len() != 6 {
            return Err(RunError::new("model.states", format!("must be the 6 states [x y z vx vy vz], found {}", m.states.len())));
        }
        if m.inputs.len() != n_u {
            return Err(RunError::new("model.inputs", format!("has {} inputs, the input stream has {n_u} columns", m.inputs.len())));
        }
        if (m.dt - dt).abs() > 1e-6 * dt {
            return Err(RunError::new("model.dt", format!("is {} s, the problem's model steps at {dt} s ({rate_name} = {rate})", m.dt)));
        }
        if let (sysid::VelocityFrame::Body, Some(k)) = (m.velocity_frame, attitude_gap) {
            return Err(RunError::new(
                "attitude",
                format!(
                    "missing at t = {:.3} s: the body-frame model needs the attitude at every model step; choose a window without the gap (start_s / end_s)",
                    model_times[k]
                ),
            ));
        }
        Ok(())
    };
    let identify = |structure: ModelStructure| -> Result<(VehicleModel, IdentificationReport), RunError> {
        // The body frame when the attitude is known at every model step, else the world frame
        // (the model's `source` says which, and why).
        let data = IdData { states: grid.state.clone(), inputs: u.clone(), dt, attitude: attitude_gap.is_none().then(|| grid.attitude.clone()) };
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
                Some(k) => format!("world-frame velocities (the attitude is missing at t = {:.3} s)", model_times[k]),
            },
            fit(&m.report.identification),
            m.report.validation.as_ref().map(|v| format!(", validation [{}]", fit(v))).unwrap_or_default()
        );
        let vm = VehicleModel {
            states: sysid::STATE_NAMES.iter().map(|s| s.to_string()).collect(),
            inputs: s.inputs.columns.clone(),
            dt,
            A: mat_to_rows(&m.A),
            B: mat_to_rows(&m.B),
            source: Some(source),
            velocity_frame: m.velocity_frame,
        };
        Ok((vm, m.report))
    };
    Ok(match spec.model {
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
        ModelChoice::Identify(st) => {
            let (m, r) = identify(st)?;
            (m, Some(r))
        }
    })
}

fn rows_to_mat(rows: &[Vec<f64>]) -> Mat<f64> {
    let n = rows.len();
    let m = rows.first().map_or(0, |r| r.len());
    Mat::from_fn(n, m, |i, j| rows[i][j])
}

fn mat_to_rows(m: &Mat<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows()).map(|i| (0..m.ncols()).map(|j| m[(i, j)]).collect()).collect()
}

/// Stage 4c: the nominal state x̄: the model simulated on the model grid from the first measured
/// state there with the grid's inputs, then brought to the sample times by linear interpolation
/// between grid steps (the identity when the sample times are the grid).
pub(super) fn nominal_state(model: &VehicleModel, grid: &Measured, u: &Mat<f64>, model_times: &[f64], times: &[f64]) -> Result<Mat<f64>, RunError> {
    let A = rows_to_mat(&model.A);
    let B = rows_to_mat(&model.B);
    let x0: Vec<f64> = (0..6).map(|j| grid.state[(0, j)]).collect();
    let on_grid = match model.velocity_frame {
        sysid::VelocityFrame::World => sysid::simulate(&A, &B, &x0, u),
        sysid::VelocityFrame::Body => sysid::simulate_in_frame(&A, &B, &x0, u, Some(&grid.attitude)),
    };
    if (0..on_grid.nrows()).any(|k| (0..6).any(|j| !on_grid[(k, j)].is_finite())) {
        return Err(RunError::new("model", "the model's simulation overflows over the horizon (unstable A); use a shorter window"));
    }
    if model_times == times {
        return Ok(on_grid);
    }
    let mut cols = Vec::with_capacity(6);
    for j in 0..6 {
        let c: Vec<f64> = (0..on_grid.nrows()).map(|k| on_grid[(k, j)]).collect();
        cols.push(preprocess::interpolate(model_times, &c, times, f64::INFINITY).map_err(pre_err("problem.model_rate_hz"))?);
    }
    let x = Mat::from_fn(times.len(), 6, |k, j| cols[j][k]);
    if (0..times.len()).any(|k| (0..6).any(|j| !x[(k, j)].is_finite())) {
        return Err(RunError::new("problem.model_rate_hz", "a sample time lies outside the model grid (internal error of the sample-time stage)"));
    }
    Ok(x)
}

// --- 5. measurements -------------------------------------------------------------------------

/// The output rows and what goes with them.
pub(super) struct Measurements {
    /// The rows of the (first-stage) problem.
    pub rows: Vec<OutputRow>,
    /// y, n_T × rows.
    pub y: Mat<f64>,
    /// The depth beam's range at the sample times (not offset), NaN = missing.
    pub range: Option<Vec<f64>>,
    pub depth_offset: Option<f64>,
    pub depth_measurement: Option<Vec<f64>>,
    pub range_spectrum: Option<preprocess::SpectralReport>,
    pub depth_noise_std: Option<f64>,
}

/// Stage 5: x, y from dead reckoning (or the `positions` stream), depth = the beam range minus
/// its first valid value. With recorded sampling the depth row is the beam's own samples, an
/// invalid one missing (never interpolated); with `rate_hz`, the resampled beam.
pub(super) fn measurements(spec: &ProblemSpec, s: &Streams, t: &Times, measured: &Measured) -> Result<Measurements, RunError> {
    let times = &t.times;
    let n_t = times.len();
    let xy_source: [Vec<f64>; 2] = match s.slam {
        Some(p) => {
            let c = resample_stream(p, "positions", times, &t.opts, &[])?;
            [c[0].clone(), c[1].clone()]
        }
        None => [measured.pos[0].clone(), measured.pos[1].clone()],
    };
    let mut range_spectrum = None;
    let mut depth_noise_std = None;
    let (range, depth_offset, depth_measurement) = match s.ranges {
        Some(r) => {
            let mut c = r.column(spec.range_beam);
            preprocess::flag_ranges(&mut c, spec.max_range_m);
            range_spectrum = super::noise::spectrum_in_window(&r.t, &c, times[0], *times.last().unwrap());
            let res = match &t.sampling {
                Sampling::Recorded { stream, .. } if stream == "ranges" => {
                    // The sample times are the beam's time stamps inside the window, in order.
                    let first = r.t.partition_point(|x| *x < times[0]);
                    depth_noise_std = super::noise::recorded_noise_std(&c[first..first + n_t]);
                    c[first..first + n_t].to_vec()
                }
                _ => {
                    depth_noise_std = super::noise::native_rate_noise_std(&r.t, &c, times, &t.opts);
                    preprocess::resample(&r.t, &c, times, &t.opts).map_err(pre_err("ranges"))?
                }
            };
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
                    OutputRow::X | OutputRow::Y if s.slam.is_some() => "positions",
                    OutputRow::X | OutputRow::Y => "dvl_velocity",
                    OutputRow::Depth => "ranges",
                },
                format!("no valid measurement for row \"{}\" in the window", r.name()),
            ));
        }
    }
    Ok(Measurements { rows, y, range, depth_offset, depth_measurement, range_spectrum, depth_noise_std })
}

// --- 6. ground truth ---------------------------------------------------------------------------

/// Stage 6: the truth at the sample times (positions; the noise-free range minus the depth
/// offset), when the run has any.
pub(super) fn ground_truth(run: &Run, spec: &ProblemSpec, s: &Streams, t: &Times, rows: &[OutputRow], depth_offset: Option<f64>) -> Result<Option<GroundTruthOutputs>, RunError> {
    let (times, n_t) = (&t.times, t.times.len());
    let gt_pos = ground_truth_position(run, times, &t.opts)?;
    let gt_range = match (run.ground_truth.as_ref().and_then(|g| g.ranges.as_ref()), s.ranges) {
        (Some(gr), Some(_)) if gr.len() >= 2 && spec.range_beam < gr.columns.len() => {
            let mut c = gr.column(spec.range_beam);
            preprocess::flag_ranges(&mut c, spec.max_range_m);
            Some(preprocess::resample(&gr.t, &c, times, &t.opts).map_err(pre_err("ground_truth.ranges"))?)
        }
        _ => None,
    };
    if gt_pos.is_none() && gt_range.is_none() {
        return Ok(None);
    }
    let position = Mat::from_fn(n_t, 3, |k, j| gt_pos.as_ref().map_or(f64::NAN, |p| p[j][k]));
    let range = gt_range.unwrap_or_else(|| vec![f64::NAN; n_t]);
    let outputs = Mat::from_fn(n_t, rows.len(), |k, i| match rows[i] {
        OutputRow::X => position[(k, 0)],
        OutputRow::Y => position[(k, 1)],
        OutputRow::Depth => range[k] - depth_offset.unwrap_or(0.0),
    });
    Ok(Some(GroundTruthOutputs { outputs, position, range }))
}

// --- 8. the baseline's input -------------------------------------------------------------------

/// Stage 8: the sonar-SLAM baseline's input on the sample times (NED; ranges not offset).
pub(super) fn navigation_input(run: &Run, s: &Streams, t: &Times, measured: &Measured, range: Option<Vec<f64>>) -> Result<Navigation, RunError> {
    let (times, n_t) = (&t.times, t.times.len());
    let vb = resample_stream(s.dvl, "dvl_velocity", times, &t.opts, &[])?;
    let at = resample_stream(s.att, "attitude", times, &t.opts, &[0, 1, 2])?;
    let to_ned = |p: [f64; 3]| match run.frame {
        Frame::Ned => p,
        Frame::Enu => preprocess::enu_to_ned(p),
    };
    let (body_velocity, attitude) = match run.frame {
        Frame::Ned => (Mat::from_fn(n_t, 3, |k, j| vb[j][k]), Mat::from_fn(n_t, 3, |k, j| at[j][k])),
        Frame::Enu => {
            // FLU body in ENU → FRD body in NED.
            let v = Mat::from_fn(n_t, 3, |k, j| if j == 0 { vb[0][k] } else { -vb[j][k] });
            let a: Vec<[f64; 3]> = (0..n_t).map(|k| preprocess::attitude_enu_to_ned([at[0][k], at[1][k], at[2][k]])).collect();
            (v, Mat::from_fn(n_t, 3, |k, j| a[k][j]))
        }
    };
    let dr = &measured.dead_reckoned;
    Ok(Navigation {
        time: times.clone(),
        body_velocity,
        attitude,
        depth: measured.depth_sensor.clone().map(|d| match run.frame {
            Frame::Ned => d,
            Frame::Enu => d.iter().map(|v| -v).collect(),
        }),
        ranges: range.unwrap_or_else(|| vec![f64::NAN; n_t]),
        initial_position: to_ned([dr[(0, 0)], dr[(0, 1)], dr[(0, 2)]]),
    })
}

#[cfg(test)]
mod tests {
    //! Each stage on its own, on a synthetic straight run: 1 m/s north at 5 m depth, yaw 0, the
    //! DVL and the beam at 5 Hz, attitude and inputs at 10 Hz, over a seabed z = 10 + 0.5 sin(0.3 x).
    use super::*;
    use crate::runs::model::GroundTruth;

    const SPEED: f64 = 1.0;
    const DEPTH: f64 = 5.0;

    fn range_at(t: f64) -> f64 {
        10.0 + 0.5 * (0.3 * SPEED * t).sin() - DEPTH
    }

    fn times(rate: f64, t0: f64, duration: f64) -> Vec<f64> {
        (0..(duration * rate).round() as usize).map(|k| t0 + k as f64 / rate).collect()
    }

    /// The closed-loop grey box at dt: v_{k+1} = 0.8 v_k + 0.2 u, p_{k+1} = p_k + dt v_k.
    fn model(dt: f64) -> VehicleModel {
        let mut a = vec![vec![0.0; 6]; 6];
        let mut b = vec![vec![0.0; 3]; 6];
        for i in 0..3 {
            a[i][i] = 1.0;
            a[i][3 + i] = dt;
            a[3 + i][3 + i] = 0.8;
        }
        b[3][0] = 0.2;
        b[5][1] = 0.2;
        VehicleModel {
            states: ["x", "y", "z", "vx", "vy", "vz"].iter().map(|s| s.to_string()).collect(),
            inputs: vec!["surge".into(), "heave".into(), "yaw_rate".into()],
            dt,
            A: a,
            B: b,
            source: Some("given".into()),
            velocity_frame: Default::default(),
        }
    }

    /// The straight run; the beam starts 0.1 s after the DVL (so the common span starts there).
    fn run() -> Run {
        let t_dvl = times(5.0, 0.0, 20.0);
        let t_beam = times(5.0, 0.1, 19.8);
        let t_att = times(10.0, 0.0, 20.0);
        let beam: Vec<Vec<f64>> = t_beam.iter().map(|&t| vec![range_at(t)]).collect();
        Run {
            name: "stages".into(),
            frame: Frame::Ned,
            input_kind: Some(InputKind::VelocityCommand),
            inputs: Some(Stream::new(&["surge", "heave", "yaw_rate"], t_att.clone(), t_att.iter().map(|_| vec![SPEED, 0.0, 0.0]).collect())),
            dvl_velocity: Some(Stream::new(&["u", "v", "w"], t_dvl.clone(), t_dvl.iter().map(|_| vec![SPEED, 0.0, 0.0]).collect())),
            ranges: Some(Stream::new(&["beam0"], t_beam.clone(), beam.clone())),
            attitude: Some(Stream::new(&["roll", "pitch", "yaw"], t_att.clone(), t_att.iter().map(|_| vec![0.0; 3]).collect())),
            depth: Some(Stream::new(&["depth"], t_dvl.clone(), t_dvl.iter().map(|_| vec![DEPTH]).collect())),
            ground_truth: Some(GroundTruth {
                position: Some(Stream::new(&["x", "y", "z"], t_dvl.clone(), t_dvl.iter().map(|&t| vec![SPEED * t, 0.0, DEPTH]).collect())),
                ranges: Some(Stream::new(&["beam0"], t_beam, beam)),
                ..GroundTruth::default()
            }),
            model: Some(model(0.5)),
            ..Run::default()
        }
    }

    fn spec() -> ProblemSpec {
        ProblemSpec::default()
    }

    #[test]
    fn select_streams_takes_what_the_variant_needs_and_names_what_is_missing() {
        let r = run();
        let s = select_streams(&r, &spec()).unwrap();
        assert!(s.ranges.is_some() && s.slam.is_none());
        let no_depth = ProblemSpec { rows: vec![OutputRow::X, OutputRow::Y], ..spec() };
        assert!(select_streams(&r, &no_depth).unwrap().ranges.is_none(), "no depth row, no ranges read");
        let mut bad = run();
        bad.dvl_velocity = None;
        assert_eq!(select_streams(&bad, &spec()).err().unwrap().field, "dvl_velocity");
        let e = select_streams(&r, &ProblemSpec { input: InputChoice::Control, ..spec() }).err().unwrap();
        assert_eq!(e.field, "input_kind");
        assert!(e.reason.contains("thruster_command"), "{}", e.reason);
        assert_eq!(select_streams(&r, &ProblemSpec { range_beam: 1, ..spec() }).err().unwrap().field, "problem.range_beam");
        assert_eq!(select_streams(&r, &ProblemSpec { variant: Variant::VisualSlam, ..spec() }).err().unwrap().field, "positions");
        let mut short = run();
        short.attitude = Some(Stream::new(&["roll", "pitch", "yaw"], vec![0.0], vec![vec![0.0; 3]]));
        assert_eq!(select_streams(&short, &spec()).err().unwrap().field, "attitude.t");
    }

    #[test]
    fn sample_times_are_the_beams_own_stamps_or_a_uniform_grid() {
        let r = run();
        let s = select_streams(&r, &spec()).unwrap();
        // Recorded: the beam's stamps inside the model grid (which starts at the common span's
        // start, the beam's first stamp 0.1 s, and steps at 2 Hz).
        let t = sample_times(&s, &spec()).unwrap();
        let beam = &r.ranges.as_ref().unwrap().t;
        assert_eq!(t.times[0], beam[0]);
        assert!(t.times.iter().all(|x| beam.contains(x)), "only the beam's own stamps");
        assert!(matches!(&t.sampling, Sampling::Recorded { stream, median_rate_hz } if stream == "ranges" && (median_rate_hz - 5.0).abs() < 1e-6));
        assert!(!t.opts.anti_alias, "no low-pass of the signal being estimated");
        assert!(!t.model_grid_is_sampling());
        let dt_model: Vec<f64> = t.model_times.windows(2).map(|w| w[1] - w[0]).collect();
        assert!(dt_model.iter().all(|d| (d - 0.5).abs() < 1e-9), "the model grid steps at model_rate_hz");
        assert!(*t.model_times.last().unwrap() >= *t.times.last().unwrap(), "the model grid covers every sample");
        assert!(t.model_times[0] <= t.times[0]);
        // Uniform (the thesis' mode): the grid itself, anti-aliased, the model on it.
        let u = sample_times(&s, &ProblemSpec { rate_hz: Some(2.0), ..spec() }).unwrap();
        assert_eq!(u.times, u.model_times);
        assert!(u.model_grid_is_sampling() && u.opts.anti_alias);
        assert!((u.times[1] - u.times[0] - 0.5).abs() < 1e-12);
        // The window and max_steps cut the samples.
        let w = sample_times(&s, &ProblemSpec { start_s: Some(5.0), end_s: Some(10.0), max_steps: Some(10), ..spec() }).unwrap();
        assert_eq!(w.times.len(), 10);
        assert!(w.times[0] >= 5.0 && *w.times.last().unwrap() <= 10.0);
        // A window outside the span names the window's field.
        assert_eq!(sample_times(&s, &ProblemSpec { start_s: Some(30.0), ..spec() }).err().unwrap().field, "problem.start_s");
        assert_eq!(sample_times(&s, &ProblemSpec { end_s: Some(0.3), ..spec() }).err().unwrap().field, "problem.end_s");
    }

    #[test]
    fn dead_reckoning_and_the_measured_state_follow_the_track() {
        let r = run();
        let s = select_streams(&r, &spec()).unwrap();
        let t = sample_times(&s, &spec()).unwrap();
        let dr = dead_reckon(&r, &s, &spec()).unwrap();
        assert_eq!(dr.t, r.dvl_velocity.as_ref().unwrap().t, "at the DVL's own rate");
        for (k, p) in dr.positions.iter().enumerate() {
            assert!((p[0] - SPEED * dr.t[k]).abs() < 1e-9 && p[1].abs() < 1e-12, "{k}: {p:?}");
        }
        let m = measured_state(&r, &s, &dr, &t.times, &t.opts).unwrap();
        for (k, &tk) in t.times.iter().enumerate().take(t.times.len() - 1) {
            assert!((m.state[(k, 0)] - SPEED * tk).abs() < 1e-9, "x at {tk}");
            assert_eq!(m.state[(k, 2)], DEPTH, "z from the depth sensor");
            assert!((m.state[(k, 3)] - SPEED).abs() < 1e-12, "world vx");
            assert_eq!(m.attitude[k], [0.0; 3]);
        }
        // A given initial position moves the whole track.
        let moved = dead_reckon(&r, &s, &ProblemSpec { initial_position: Some([3.0, -2.0, 1.0]), ..spec() }).unwrap();
        assert!((moved.positions[10][0] - (3.0 + SPEED * moved.t[10])).abs() < 1e-9 && (moved.positions[10][1] + 2.0).abs() < 1e-12);
    }

    #[test]
    fn the_nominal_state_is_the_model_on_its_grid_brought_to_the_sample_times() {
        let r = run();
        let s = select_streams(&r, &spec()).unwrap();
        let t = sample_times(&s, &spec()).unwrap();
        let dr = dead_reckon(&r, &s, &spec()).unwrap();
        let grid = measured_state(&r, &s, &dr, &t.model_times, &t.model_opts).unwrap();
        let u = inputs_at(&s, &t.model_times, &t.model_opts, true).unwrap();
        assert_eq!((u.nrows(), u.ncols()), (t.model_times.len(), 3));
        let (m, id) = vehicle_model(&r, &s, &spec(), &t.model_times, &grid, &u).unwrap();
        assert!(id.is_none() && m.dt == 0.5, "auto takes the run's model at the model rate");
        let x = nominal_state(&m, &grid, &u, &t.model_times, &t.times).unwrap();
        assert_eq!(x.nrows(), t.times.len());
        // On the grid: the model's own recursion from the first measured state (v = u steady).
        let on_grid = nominal_state(&m, &grid, &u, &t.model_times, &t.model_times).unwrap();
        for k in 1..on_grid.nrows() {
            let want = on_grid[(k - 1, 0)] + 0.5 * on_grid[(k - 1, 3)];
            assert!((on_grid[(k, 0)] - want).abs() < 1e-12, "x recursion at {k}");
        }
        // Between grid steps: linear interpolation of the grid's x̄.
        for (k, &tk) in t.times.iter().enumerate() {
            let j = t.model_times.partition_point(|g| *g <= tk).clamp(1, t.model_times.len() - 1);
            let (g0, g1) = (t.model_times[j - 1], t.model_times[j]);
            let w = (tk - g0) / (g1 - g0);
            let want = on_grid[(j - 1, 0)] * (1.0 - w) + on_grid[(j, 0)] * w;
            assert!((x[(k, 0)] - want).abs() < 1e-9, "sample {k} at {tk}: {} vs {want}", x[(k, 0)]);
        }
        // A model at another rate is refused by `run`, identified by `auto`.
        let (m2, id2) = vehicle_model(&r, &s, &ProblemSpec { model_rate_hz: 4.0, ..spec() }, &t.model_times, &grid, &u).unwrap();
        assert!(id2.is_some() && m2.dt == 0.25);
        assert_eq!(vehicle_model(&r, &s, &ProblemSpec { model: ModelChoice::Run, model_rate_hz: 4.0, ..spec() }, &t.model_times, &grid, &u).err().unwrap().field, "model.dt");
        // A gap in the inputs on the model grid is refused, naming the column.
        let mut gap = run();
        gap.inputs.as_mut().unwrap().values[40][0] = None;
        gap.inputs.as_mut().unwrap().values[41][0] = None;
        let sg = select_streams(&gap, &spec()).unwrap();
        let o = ResampleOptions { max_gap_s: 0.1, ..t.model_opts.clone() };
        let e = inputs_at(&sg, &t.model_times, &o, true).err().unwrap();
        assert_eq!(e.field, "inputs.values[0]");
        assert!(inputs_at(&sg, &t.model_times, &o, false).is_ok(), "at the sample times a gap is missing data, not an error");
    }

    #[test]
    fn measurements_keep_the_beams_samples_and_mark_invalid_ones_missing() {
        let mut r = run();
        r.ranges.as_mut().unwrap().values[7][0] = Some(-1.0);
        let s = select_streams(&r, &spec()).unwrap();
        let t = sample_times(&s, &spec()).unwrap();
        let dr = dead_reckon(&r, &s, &spec()).unwrap();
        let m_state = measured_state(&r, &s, &dr, &t.times, &t.opts).unwrap();
        let m = measurements(&spec(), &s, &t, &m_state).unwrap();
        assert_eq!(m.rows, vec![OutputRow::X, OutputRow::Y, OutputRow::Depth]);
        let offset = m.depth_offset.unwrap();
        assert_eq!(offset, range_at(t.times[0]), "the first valid range");
        for (k, &tk) in t.times.iter().enumerate() {
            if k == 7 {
                assert!(m.y[(k, 2)].is_nan(), "a range ≤ 0 is missing, not interpolated");
            } else {
                assert_eq!(m.y[(k, 2)], range_at(tk) - offset, "sample {k}: the beam's own value");
            }
            assert_eq!(m.y[(k, 0)], m_state.state[(k, 0)], "x is the dead-reckoned position");
        }
        assert!(m.depth_noise_std.is_some_and(|s| s < 0.01), "the smooth seabed's noise estimate: {:?}", m.depth_noise_std);
        // The two-stage variant's first stage has no depth row; the depth measurement stays.
        let m2 = measurements(&ProblemSpec { variant: Variant::TwoStage, ..spec() }, &s, &t, &m_state).unwrap();
        assert_eq!(m2.rows, vec![OutputRow::X, OutputRow::Y]);
        assert!(m2.depth_measurement.is_some());
        // No valid range at all names the beam.
        let mut none = run();
        for v in &mut none.ranges.as_mut().unwrap().values {
            v[0] = Some(500.0);
        }
        let s3 = select_streams(&none, &spec()).unwrap();
        assert_eq!(measurements(&spec(), &s3, &t, &m_state).err().unwrap().field, "ranges.values[0]");
    }

    #[test]
    fn the_ground_truth_and_the_baselines_input_are_on_the_same_samples() {
        let r = run();
        let s = select_streams(&r, &spec()).unwrap();
        let t = sample_times(&s, &spec()).unwrap();
        let dr = dead_reckon(&r, &s, &spec()).unwrap();
        let m_state = measured_state(&r, &s, &dr, &t.times, &t.opts).unwrap();
        let m = measurements(&spec(), &s, &t, &m_state).unwrap();
        let g = ground_truth(&r, &spec(), &s, &t, &m.rows, m.depth_offset).unwrap().expect("the run has a truth");
        for (k, &tk) in t.times.iter().enumerate() {
            assert!((g.position[(k, 0)] - SPEED * tk).abs() < 1e-9);
            assert!((g.outputs[(k, 2)] - m.y[(k, 2)]).abs() < 1e-12, "noise-free: the truth is the measurement");
            assert!((g.range[k] - range_at(tk)).abs() < 1e-12);
        }
        let mut no_truth = run();
        no_truth.ground_truth = None;
        assert!(ground_truth(&no_truth, &spec(), &s, &t, &m.rows, m.depth_offset).unwrap().is_none());
        let nav = navigation_input(&r, &s, &t, &m_state, m.range.clone()).unwrap();
        assert_eq!(nav.time, t.times);
        assert_eq!(nav.ranges, m.range.unwrap(), "ranges not offset");
        assert!((nav.body_velocity[(3, 0)] - SPEED).abs() < 1e-12);
        let d0 = &m_state.dead_reckoned;
        assert_eq!(nav.initial_position, [d0[(0, 0)], d0[(0, 1)], d0[(0, 2)]], "NED: the dead-reckoned position at the first sample");
        assert_eq!(nav.depth.as_ref().unwrap()[0], DEPTH);
        // An ENU run: FLU body velocities and ENU positions turned to NED.
        let mut enu = run();
        enu.frame = Frame::Enu;
        enu.dvl_velocity = Some(Stream::new(&["u", "v", "w"], enu.dvl_velocity.as_ref().unwrap().t.clone(), vec![vec![SPEED, 0.5, 0.0]; 100]));
        let se = select_streams(&enu, &spec()).unwrap();
        let dre = dead_reckon(&enu, &se, &spec()).unwrap();
        let me = measured_state(&enu, &se, &dre, &t.times, &t.opts).unwrap();
        let ne = navigation_input(&enu, &se, &t, &me, None).unwrap();
        assert!((ne.body_velocity[(3, 1)] + 0.5).abs() < 1e-12, "FLU v → FRD −v");
        assert!(ne.ranges.iter().all(|v| v.is_nan()), "no depth row: no ranges");
    }
}
