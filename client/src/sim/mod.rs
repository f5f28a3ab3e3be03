//! The vehicle-run simulator: seabed, vehicle, current, sensors and missions, deterministic for
//! a seed, with ground truth exported alongside every run.
//!
//! [`simulate`] flies a [`SimConfig`] in two passes: first the vehicle (RK4 at `sim_rate_hz`,
//! 100 Hz by default, with guidance at 10 Hz and the velocity controller at 20 Hz, both
//! zero-order held), then the sensors on the recorded true trajectory (the dynamics do not
//! depend on the seabed, so the seabed grid is built over the area actually crossed). Every
//! random source has its own ChaCha8 stream derived from `seed`, so changing one sensor's
//! settings does not change another's noise.
//!
//! The result is the service's run model [`Run`] (NED world, FRD body; see
//! `sdpgd_server::runs::model`) plus a [`SimReport`].

pub mod current;
pub mod mission;
pub mod seabed;
pub mod sensors;
pub mod vehicle;

use std::io::Write;
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sdpgd_server::runs::{Frame, GroundTruth, InputKind, Run, Stream};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use current::{Current, CurrentParams};
use mission::{DepthHold, Guidance, Mission};
use seabed::{Extent, Seabed, SeabedParams};
use sensors::{SensorParams, SlamTracker, gauss, measure_range, snr_db, true_ranges};
use vehicle::{ControllerParams, VehicleParams, VehicleState, VelocityCommand, VelocityController};

/// A simulator input that cannot be used: the field path and the reason.
#[derive(Clone, Debug, PartialEq, Error)]
#[error("{field}: {reason}")]
pub struct SimError {
    pub field: String,
    pub reason: String,
}

impl SimError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        SimError { field: field.into(), reason: reason.into() }
    }
}

/// Everything a simulated run depends on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Run name (default: from the mission, distortion, noise and seed).
    pub name: Option<String>,
    /// Seed of every random source of the run (current, sensor noise, dropouts, SLAM drift).
    /// The seabed has its own seed in `seabed.seed`.
    pub seed: u64,
    /// Simulated time, s (a lawnmower ends earlier when its last track is done).
    pub duration: f64,
    /// Integration rate, Hz.
    pub sim_rate_hz: f64,
    /// Which input the run records: velocity commands (10 Hz, the thesis' reference input) or
    /// thruster commands (20 Hz, the control input).
    pub input_kind: InputKind,
    pub mission: Mission,
    pub depth_hold: DepthHold,
    pub seabed: SeabedParams,
    pub vehicle: VehicleParams,
    pub controller: ControllerParams,
    pub current: CurrentParams,
    pub sensors: SensorParams,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            name: None,
            seed: 0,
            duration: 55.0,
            sim_rate_hz: 100.0,
            input_kind: InputKind::VelocityCommand,
            mission: Mission::straight(),
            depth_hold: DepthHold::default(),
            seabed: SeabedParams::default(),
            vehicle: VehicleParams::default(),
            controller: ControllerParams::default(),
            current: CurrentParams::default(),
            sensors: SensorParams::default(),
        }
    }
}

/// Longest simulated run, s.
pub const MAX_DURATION: f64 = 4.0 * 3600.0;

impl SimConfig {
    /// Check every field; errors name it.
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.duration.is_finite() && self.duration > 0.0 && self.duration <= MAX_DURATION) {
            return Err(SimError::new("duration", format!("must be in (0, {MAX_DURATION}] s")));
        }
        if !(self.sim_rate_hz.is_finite() && self.sim_rate_hz >= 20.0 && self.sim_rate_hz <= 2000.0) {
            return Err(SimError::new("sim_rate_hz", "must be in [20, 2000] Hz"));
        }
        if let Some(n) = &self.name {
            if n.trim().is_empty() {
                return Err(SimError::new("name", "must not be empty when given"));
            }
        }
        self.mission.validate("mission")?;
        if !(self.depth_hold.gain.is_finite() && self.depth_hold.gain >= 0.0) {
            return Err(SimError::new("depth_hold.gain", "must be finite and >= 0"));
        }
        if !(self.depth_hold.max_heave.is_finite() && self.depth_hold.max_heave > 0.0) {
            return Err(SimError::new("depth_hold.max_heave", "must be a positive number"));
        }
        self.seabed.validate("seabed")?;
        self.vehicle.validate("vehicle")?;
        let c = &self.controller;
        if !(c.rate_hz.is_finite() && c.rate_hz > 0.0 && c.rate_hz <= self.sim_rate_hz) {
            return Err(SimError::new("controller.rate_hz", "must be positive and at most sim_rate_hz"));
        }
        for (name, g) in [("surge", c.surge), ("heave", c.heave), ("yaw_rate", c.yaw_rate)] {
            if ![g.kp, g.ki, g.kd].iter().all(|v| v.is_finite() && *v >= 0.0) {
                return Err(SimError::new(format!("controller.{name}"), "gains must be finite and >= 0"));
            }
        }
        self.current.validate("current")?;
        self.sensors.validate("sensors")?;
        for (name, rate) in [
            ("sensors.dvl_rate_hz", self.sensors.dvl_rate_hz),
            ("sensors.imu_rate_hz", self.sensors.imu_rate_hz),
            ("sensors.depth_rate_hz", self.sensors.depth_rate_hz),
            ("sensors.slam_rate_hz", self.sensors.slam_rate_hz),
        ] {
            if rate > self.sim_rate_hz {
                return Err(SimError::new(name, format!("must be at most sim_rate_hz ({} Hz)", self.sim_rate_hz)));
            }
        }
        Ok(())
    }

    /// The default run name.
    pub fn run_name(&self) -> String {
        self.name.clone().unwrap_or_else(|| {
            format!(
                "sim-{}-D{}-sigma{}-current{}-seed{}",
                self.mission.kind(),
                self.seabed.distortion,
                self.sensors.range_std,
                self.current.mean_speed,
                self.seed
            )
        })
    }
}

/// Facts about a simulated run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimReport {
    /// Simulated time, s.
    pub duration: f64,
    /// Range noise σ, m.
    pub range_std: f64,
    /// SNR of the ranges, dB: 10·log₁₀(mean r² / σ²) over the true ranges (`None` for σ = 0).
    pub snr_db: Option<f64>,
    /// SNR of the range *variation*, dB: 10·log₁₀(var r / σ²) (the seabed's relief against the
    /// noise; `None` for σ = 0 or a constant range).
    pub snr_variation_db: Option<f64>,
    /// Range samples over all range columns.
    pub range_samples: usize,
    /// Range samples lost to dropouts.
    pub range_dropouts: usize,
    /// Range samples without a return within range.
    pub range_no_return: usize,
    /// Visual-SLAM outliers.
    pub slam_outliers: usize,
    /// Visual-SLAM lost frames.
    pub slam_lost: usize,
    /// Mean surge speed over ground after the first 15 s, m/s.
    pub mean_surge_after_settling: Option<f64>,
    /// Fraction of controller updates with a saturated thruster.
    pub saturated_fraction: f64,
    /// Seabed roughness over its grid: RMS height deviation, m, and RMS slope.
    pub seabed_rms_height: f64,
    pub seabed_rms_slope: f64,
    /// The seabed's grid.
    pub seabed_extent: Extent,
}

/// A simulated run with its ground truth and report.
pub struct Simulation {
    pub config: SimConfig,
    pub run: Run,
    pub report: SimReport,
    /// True state at every integration step: (t, state).
    pub trajectory: Vec<(f64, VehicleState)>,
    /// The seabed crossed.
    pub seabed: Seabed,
}

fn rng_for(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

fn period_steps(sim_rate: f64, rate: f64) -> usize {
    ((sim_rate / rate).round() as usize).max(1)
}

fn opt_stream(columns: &[&str], t: Vec<f64>, values: Vec<Vec<Option<f64>>>) -> Stream {
    Stream { columns: columns.iter().map(|c| c.to_string()).collect(), t, values }
}

/// Simulate a run.
pub fn simulate(config: &SimConfig) -> Result<Simulation, SimError> {
    config.validate()?;
    let sim_rate = config.sim_rate_hz;
    let dt = 1.0 / sim_rate;
    let steps = (config.duration * sim_rate).round() as usize;
    let vp = &config.vehicle;

    // ---- pass 1: the vehicle ----
    let mut rng_current = rng_for(config.seed, 1);
    let mut current = Current::new(&config.current, &mut rng_current);
    let mut guidance = Guidance::new(&config.mission, &config.depth_hold);
    let mut controller = VelocityController::new(&config.controller);
    let guidance_period = period_steps(sim_rate, 10.0);
    let control_period = period_steps(sim_rate, config.controller.rate_hz);
    let control_dt = control_period as f64 * dt;

    let mut state = config.mission.initial_state();
    let mut trajectory = Vec::with_capacity(steps + 1);
    let mut currents = Vec::with_capacity(steps + 1);
    let mut cmd_log: Vec<(f64, VelocityCommand)> = Vec::new();
    let mut thruster_log: Vec<(f64, [f64; 3])> = Vec::new();
    let mut cmd = VelocityCommand::default();
    let mut tau = [0.0; 6];
    let mut saturated = 0usize;
    let mut last_step = steps;
    for k in 0..=steps {
        let t = k as f64 * dt;
        trajectory.push((t, state));
        currents.push(current.velocity());
        if k == steps {
            break;
        }
        if k % guidance_period == 0 {
            if guidance.finished() {
                last_step = k;
                break;
            }
            cmd = guidance.command(t, &state);
            cmd_log.push((t, cmd));
        }
        if k % control_period == 0 {
            let n = controller.update(vp, &cmd, &state, control_dt);
            if n.iter().any(|x| x.abs() >= vp.command_limit) {
                saturated += 1;
            }
            thruster_log.push((t, n));
            tau = vp.tau(n);
        }
        state = vehicle::rk4_step(vp, &state, &tau, current.velocity(), dt);
        if !state.eta.iter().chain(state.nu.iter()).all(|v| v.is_finite()) {
            return Err(SimError::new("vehicle", format!("the dynamics diverged at t = {t:.2} s; check the vehicle and controller parameters")));
        }
        current.step(dt, &mut rng_current);
    }
    let duration = last_step as f64 * dt;

    // ---- the seabed over the area crossed ----
    let margin = 5.0 + (config.sensors.max_range * config.sensors.beam_angle_deg.to_radians().sin()).min(20.0);
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for (_, s) in &trajectory {
        x0 = x0.min(s.eta[0]);
        x1 = x1.max(s.eta[0]);
        y0 = y0.min(s.eta[1]);
        y1 = y1.max(s.eta[1]);
    }
    let extent = Extent { x_min: x0 - margin, x_max: x1 + margin, y_min: y0 - margin, y_max: y1 + margin };
    let seabed = Seabed::new(&config.seabed, extent)?;

    // ---- pass 2: the sensors ----
    let sp = &config.sensors;
    let n_steps = last_step;
    let pose = |k: usize| {
        let s = &trajectory[k].1;
        ([s.eta[0], s.eta[1], s.eta[2]], [s.eta[3], s.eta[4], s.eta[5]])
    };
    let range_cols_owned = sp.range_columns();
    let range_cols: Vec<&str> = range_cols_owned.iter().map(|s| s.as_str()).collect();

    // DVL: velocity and ranges.
    let mut rng_dvl = rng_for(config.seed, 2);
    let mut rng_ranges = rng_for(config.seed, 3);
    let p_dvl = period_steps(sim_rate, sp.dvl_rate_hz);
    let (mut t_dvl, mut v_dvl, mut r_meas, mut r_true) = (vec![], vec![], vec![], vec![]);
    let (mut dropouts, mut no_return, mut range_samples) = (0usize, 0usize, 0usize);
    let mut true_for_snr = Vec::new();
    for k in (0..=n_steps).step_by(p_dvl) {
        let (pos, att) = pose(k);
        let truth = true_ranges(sp, &seabed, pos, att);
        let meas: Vec<Option<f64>> = truth.iter().map(|r| measure_range(sp, *r, &mut rng_ranges)).collect();
        for (tr, m) in truth.iter().zip(&meas) {
            range_samples += 1;
            match (tr, m) {
                (None, _) => no_return += 1,
                (Some(r), None) => {
                    dropouts += 1;
                    true_for_snr.push(*r);
                }
                (Some(r), Some(_)) => true_for_snr.push(*r),
            }
        }
        let janus_ok = meas.iter().take(4).filter(|m| m.is_some()).count() >= 3;
        let nu = trajectory[k].1.nu;
        let noise = [gauss(&mut rng_dvl), gauss(&mut rng_dvl), gauss(&mut rng_dvl)];
        let v: Vec<Option<f64>> = (0..3).map(|i| janus_ok.then(|| nu[i] + sp.dvl_velocity_std * noise[i])).collect();
        t_dvl.push(trajectory[k].0);
        v_dvl.push(v);
        r_meas.push(meas);
        r_true.push(truth);
    }

    // IMU attitude.
    let mut rng_imu = rng_for(config.seed, 4);
    let p_imu = period_steps(sim_rate, sp.imu_rate_hz);
    let (mut t_imu, mut a_imu) = (vec![], vec![]);
    for k in (0..=n_steps).step_by(p_imu) {
        let (_, att) = pose(k);
        let n = [gauss(&mut rng_imu), gauss(&mut rng_imu), gauss(&mut rng_imu)];
        t_imu.push(trajectory[k].0);
        a_imu.push(vec![
            Some(att[0] + sp.attitude_std * n[0]),
            Some(att[1] + sp.attitude_std * n[1]),
            Some(vehicle::wrap_angle(att[2] + sp.attitude_std * n[2])),
        ]);
    }

    // Depth sensor.
    let mut rng_depth = rng_for(config.seed, 5);
    let p_depth = period_steps(sim_rate, sp.depth_rate_hz);
    let (mut t_depth, mut z_depth) = (vec![], vec![]);
    for k in (0..=n_steps).step_by(p_depth) {
        t_depth.push(trajectory[k].0);
        z_depth.push(vec![Some(trajectory[k].1.eta[2] + sp.depth_std * gauss(&mut rng_depth))]);
    }

    // Visual SLAM.
    let (mut slam_outliers, mut slam_lost) = (0usize, 0usize);
    let positions = if sp.slam {
        let mut rng_slam = rng_for(config.seed, 6);
        let mut tracker = SlamTracker::new(sp, &mut rng_slam);
        let p_slam = period_steps(sim_rate, sp.slam_rate_hz);
        let slam_dt = p_slam as f64 * dt;
        let (mut t, mut v) = (vec![], vec![]);
        for k in (0..=n_steps).step_by(p_slam) {
            let (pos, _) = pose(k);
            let (m, outlier) = tracker.measure(sp, pos, if k == 0 { 0.0 } else { slam_dt }, &mut rng_slam);
            slam_outliers += outlier as usize;
            slam_lost += m.is_none() as usize;
            t.push(trajectory[k].0);
            v.push(match m {
                Some(p) => p.iter().map(|x| Some(*x)).collect(),
                None => vec![None; 3],
            });
        }
        Some(opt_stream(&["x", "y", "z"], t, v))
    } else {
        None
    };

    // Ground truth at 20 Hz.
    let p_gt = period_steps(sim_rate, 20.0);
    let (mut t_gt, mut gt_pos, mut gt_att, mut gt_sb, mut gt_cur) = (vec![], vec![], vec![], vec![], vec![]);
    for k in (0..=n_steps).step_by(p_gt) {
        let (pos, att) = pose(k);
        t_gt.push(trajectory[k].0);
        gt_pos.push(pos.to_vec());
        gt_att.push(att.to_vec());
        gt_sb.push(vec![seabed.height(pos[0], pos[1])]);
        gt_cur.push(currents[k].to_vec());
    }

    // Inputs.
    let inputs = match config.input_kind {
        InputKind::VelocityCommand => Stream::new(
            &["surge", "heave", "yaw_rate"],
            cmd_log.iter().map(|(t, _)| *t).collect(),
            cmd_log.iter().map(|(_, c)| vec![c.surge, c.heave, c.yaw_rate]).collect(),
        ),
        InputKind::ThrusterCommand => Stream::new(
            &["thruster0", "thruster1", "thruster2"],
            thruster_log.iter().map(|(t, _)| *t).collect(),
            thruster_log.iter().map(|(_, n)| n.to_vec()).collect(),
        ),
    };

    let settle: Vec<f64> = trajectory.iter().filter(|(t, _)| *t >= 15.0).map(|(_, s)| s.nu[0]).collect();
    let (snr, snr_var) = snr_db(&true_for_snr, sp.range_std);
    let (rms_h, rms_slope) = seabed.roughness();
    let report = SimReport {
        duration,
        range_std: sp.range_std,
        snr_db: snr,
        snr_variation_db: snr_var,
        range_samples,
        range_dropouts: dropouts,
        range_no_return: no_return,
        slam_outliers,
        slam_lost,
        mean_surge_after_settling: (!settle.is_empty()).then(|| settle.iter().sum::<f64>() / settle.len() as f64),
        saturated_fraction: saturated as f64 / thruster_log.len().max(1) as f64,
        seabed_rms_height: rms_h,
        seabed_rms_slope: rms_slope,
        seabed_extent: seabed.extent(),
    };

    let run = Run {
        name: config.run_name(),
        description: Some(format!(
            "simulated {} run: {:.1} s, seabed distortion {} (seed {}), range noise σ = {} m{}, current {} m/s towards {:.0}°, run seed {}",
            config.mission.kind(),
            duration,
            config.seabed.distortion,
            config.seabed.seed,
            sp.range_std,
            snr.map(|s| format!(" (SNR {s:.1} dB)")).unwrap_or_default(),
            config.current.mean_speed,
            config.current.mean_direction.to_degrees(),
            config.seed
        )),
        frame: Frame::Ned,
        seabed_id: Some(config.seabed.id()),
        origin: None,
        input_kind: Some(config.input_kind),
        inputs: Some(inputs),
        dvl_velocity: Some(opt_stream(&["u", "v", "w"], t_dvl.clone(), v_dvl)),
        ranges: Some(opt_stream(&range_cols, t_dvl.clone(), r_meas)),
        // The simulated mounting, one FRD direction per range column (the Janus beams, then the
        // altimeter), so footprints follow the configured geometry.
        beam_directions: Some(sp.beam_directions()),
        attitude: Some(opt_stream(&["roll", "pitch", "yaw"], t_imu, a_imu)),
        depth: Some(opt_stream(&["depth"], t_depth, z_depth)),
        positions,
        ground_truth: Some(GroundTruth {
            position: Some(Stream::new(&["x", "y", "z"], t_gt.clone(), gt_pos)),
            attitude: Some(Stream::new(&["roll", "pitch", "yaw"], t_gt.clone(), gt_att)),
            ranges: Some(opt_stream(&range_cols, t_dvl, r_true)),
            seabed: Some(Stream::new(&["z_seabed"], t_gt.clone(), gt_sb)),
            current: Some(Stream::new(&["cx", "cy", "cz"], t_gt, gt_cur)),
        }),
        model: None,
    };
    run.validate().map_err(|e| SimError::new(format!("run.{}", e.field), format!("simulator produced an invalid run: {}", e.reason)))?;
    trajectory.truncate(n_steps + 1);
    Ok(Simulation { config: config.clone(), run, report, trajectory, seabed })
}

/// Write every stream of `run` as `DIR/<stream>.csv` (`t` then the columns; empty cells for
/// missing values), ground truth as `DIR/ground_truth_<stream>.csv`. Returns the files written.
pub fn write_csv(run: &Run, dir: &Path) -> std::io::Result<Vec<std::path::PathBuf>> {
    std::fs::create_dir_all(dir)?;
    let mut streams: Vec<(String, &Stream)> = Vec::new();
    for (name, s) in [
        ("inputs", &run.inputs),
        ("dvl_velocity", &run.dvl_velocity),
        ("ranges", &run.ranges),
        ("attitude", &run.attitude),
        ("depth", &run.depth),
        ("positions", &run.positions),
    ] {
        if let Some(s) = s {
            streams.push((name.to_string(), s));
        }
    }
    if let Some(gt) = &run.ground_truth {
        for (name, s) in [
            ("position", &gt.position),
            ("attitude", &gt.attitude),
            ("ranges", &gt.ranges),
            ("seabed", &gt.seabed),
            ("current", &gt.current),
        ] {
            if let Some(s) = s {
                streams.push((format!("ground_truth_{name}"), s));
            }
        }
    }
    let mut written = Vec::new();
    for (name, s) in streams {
        let path = dir.join(format!("{name}.csv"));
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path)?);
        writeln!(f, "t,{}", s.columns.join(","))?;
        for (t, row) in s.t.iter().zip(&s.values) {
            write!(f, "{t}")?;
            for v in row {
                match v {
                    Some(x) => write!(f, ",{x}")?,
                    None => write!(f, ",")?,
                }
            }
            writeln!(f)?;
        }
        f.flush()?;
        written.push(path);
    }
    Ok(written)
}
