//! The run data model: what a vehicle recorded, as the service accepts it (JSON).
//!
//! A run is a set of time-stamped **streams**, each with its own rate, as recorded. Nothing is
//! resampled or filled here; the problem builder aligns streams later. Missing or invalid samples
//! are `null` (not a made-up number) and stay missing.
//!
//! Conventions (documented once, used by the simulator, the bag importer and the problem builder):
//! - times `t` in seconds, strictly increasing within a stream; all streams share one clock;
//! - world frame **NED** (x north, y east, z down; depth = z) unless `frame` says `enu`;
//! - body frame **FRD** (x forward/surge, y right/sway, z down/heave);
//! - attitude as roll, pitch, yaw (rad, ZYX Euler: R = Rz(yaw)·Ry(pitch)·Rx(roll), body → world);
//! - DVL velocity in the body frame (m/s); beam ranges as slant ranges (m) of each beam;
//! - ground truth, when known (simulator, `pose_gt`), in the same world frame.

use serde::{Deserialize, Serialize};
use thiserror::Error;
use utoipa::ToSchema;

/// World-frame convention of positions and attitude.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Frame {
    /// x north, y east, z down (REP-105 `*_ned`, UUV Simulator's `world_ned`).
    #[default]
    Ned,
    /// x east, y north, z up (REP-103).
    Enu,
}

/// What the input stream holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum InputKind {
    /// Velocity commands (the thesis' *reference input*): columns e.g. surge, heave, yaw rate.
    VelocityCommand,
    /// Thruster commands (the thesis' *control input*), one column per thruster.
    ThrusterCommand,
}

/// One time-stamped stream: `values[k]` was recorded at `t[k]`; `null` marks a missing value.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Stream {
    /// Column names, e.g. `["u", "v", "w"]`.
    pub columns: Vec<String>,
    /// Sample times, seconds, strictly increasing.
    pub t: Vec<f64>,
    /// One row per sample, `columns.len()` entries each.
    pub values: Vec<Vec<Option<f64>>>,
}

impl Stream {
    /// A stream from complete rows.
    pub fn new(columns: &[&str], t: Vec<f64>, values: Vec<Vec<f64>>) -> Stream {
        Stream {
            columns: columns.iter().map(|c| c.to_string()).collect(),
            t,
            values: values.into_iter().map(|r| r.into_iter().map(|v| v.is_finite().then_some(v)).collect()).collect(),
        }
    }
    pub fn len(&self) -> usize {
        self.t.len()
    }
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }
    /// Column `j` as f64 with NaN for missing.
    pub fn column(&self, j: usize) -> Vec<f64> {
        self.values.iter().map(|r| r.get(j).copied().flatten().unwrap_or(f64::NAN)).collect()
    }
    /// Index of the named column.
    pub fn column_index(&self, name: &str) -> Option<usize> {
        self.columns.iter().position(|c| c == name)
    }

    /// Check times and row widths; `field` names the stream in errors.
    pub fn validate(&self, field: &str) -> Result<(), RunError> {
        if self.columns.is_empty() {
            return Err(RunError::new(format!("{field}.columns"), "needs at least one column"));
        }
        if self.t.len() != self.values.len() {
            return Err(RunError::new(
                format!("{field}.values"),
                format!("has {} rows but `t` has {} entries", self.values.len(), self.t.len()),
            ));
        }
        for (k, w) in self.t.windows(2).enumerate() {
            if !(w[1] > w[0]) {
                return Err(RunError::new(format!("{field}.t[{}]", k + 1), "times must be strictly increasing"));
            }
        }
        for (k, t) in self.t.iter().enumerate() {
            if !t.is_finite() {
                return Err(RunError::new(format!("{field}.t[{k}]"), "must be a finite number"));
            }
        }
        for (k, row) in self.values.iter().enumerate() {
            if row.len() != self.columns.len() {
                return Err(RunError::new(
                    format!("{field}.values[{k}]"),
                    format!("has {} entries, expected {} (one per column)", row.len(), self.columns.len()),
                ));
            }
            if let Some(j) = row.iter().position(|v| v.is_some_and(|x| !x.is_finite())) {
                return Err(RunError::new(format!("{field}.values[{k}][{j}]"), "must be finite or null"));
            }
        }
        Ok(())
    }

    /// Append `other` (same columns, later times).
    pub fn append(&mut self, other: &Stream, field: &str) -> Result<(), RunError> {
        if self.columns.is_empty() {
            *self = other.clone();
            return Ok(());
        }
        if other.columns != self.columns {
            return Err(RunError::new(format!("{field}.columns"), format!("must match the run's columns {:?}", self.columns)));
        }
        if let (Some(last), Some(first)) = (self.t.last(), other.t.first()) {
            if !(first > last) {
                return Err(RunError::new(
                    format!("{field}.t[0]"),
                    format!("batch starts at {first} s, not after the run's last sample at {last} s"),
                ));
            }
        }
        self.t.extend_from_slice(&other.t);
        self.values.extend(other.values.iter().cloned());
        Ok(())
    }
}

/// The discrete linear vehicle model x_{k+1} = A x_k + B u_k at sample time `dt`.
#[allow(non_snake_case)]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct VehicleModel {
    /// State names, e.g. `["x", "y", "z", "vx", "vy", "vz"]`.
    pub states: Vec<String>,
    /// Input names (must match the input stream's columns).
    pub inputs: Vec<String>,
    pub dt: f64,
    /// n_x × n_x, rows.
    pub A: Vec<Vec<f64>>,
    /// n_x × n_u, rows.
    pub B: Vec<Vec<f64>>,
    /// How the model was obtained (e.g. `"identified: grey-box, fit 97.1 %"`, `"given"`).
    #[serde(default)]
    pub source: Option<String>,
    /// The frame of the velocity states A and B act on (`"world"`, the default, or
    /// `"body"`: body-frame velocities, the position increment turned to the world by the
    /// attitude; see `estimator::sysid`, "Velocity frame"). A body-frame model needs the run's attitude
    /// at every sample time.
    #[serde(default)]
    #[schema(value_type = crate::schema::VelocityFrame)]
    pub velocity_frame: estimator::sysid::VelocityFrame,
}

/// Ground truth recorded with a run (simulator, or `pose_gt` in a bag).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GroundTruth {
    /// True position `[x, y, z]`.
    #[serde(default)]
    pub position: Option<Stream>,
    /// True attitude `[roll, pitch, yaw]`.
    #[serde(default)]
    pub attitude: Option<Stream>,
    /// Noise-free beam ranges, same columns as `Run::ranges`.
    #[serde(default)]
    pub ranges: Option<Stream>,
    /// True seabed elevation under the vehicle `[z_seabed]` (world z, positive down in NED).
    #[serde(default)]
    pub seabed: Option<Stream>,
    /// True water current `[cx, cy, cz]` (world frame).
    #[serde(default)]
    pub current: Option<Stream>,
}

/// A geodetic position, degrees on WGS 84 (latitude north positive, longitude east positive).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GeodeticOrigin {
    /// Latitude, degrees, −90 … 90.
    pub latitude: f64,
    /// Longitude, degrees, −180 … 180.
    pub longitude: f64,
}

impl GeodeticOrigin {
    /// Check the ranges; `field` is the origin's path (e.g. `origin`).
    pub fn validate(&self, field: &str) -> Result<(), RunError> {
        if !(self.latitude.is_finite() && (-90.0..=90.0).contains(&self.latitude)) {
            return Err(RunError::new(format!("{field}.latitude"), "must be a latitude in degrees, -90 to 90"));
        }
        if !(self.longitude.is_finite() && (-180.0..=180.0).contains(&self.longitude)) {
            return Err(RunError::new(format!("{field}.longitude"), "must be a longitude in degrees, -180 to 180"));
        }
        Ok(())
    }
}

/// A vehicle run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Run {
    /// Human-readable name (e.g. the bag's file name).
    pub name: String,
    #[serde(default)]
    pub description: Option<String>,
    #[serde(default)]
    pub frame: Frame,
    /// Identifier of the seabed the run crossed (runs over the same seabed can map for each other).
    #[serde(default)]
    pub seabed_id: Option<String>,
    /// Where the world frame's origin (x = y = 0, NED) lies on the WGS 84 ellipsoid, when known:
    /// the grid exports then place the grid in the origin's UTM zone (see `server/README.md`,
    /// "Grid exports"); without it they use a local engineering CRS in metres at the origin.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<GeodeticOrigin>,
    /// What `inputs` holds.
    #[serde(default)]
    pub input_kind: Option<InputKind>,
    /// Inputs (velocity or thruster commands).
    #[serde(default)]
    pub inputs: Option<Stream>,
    /// DVL velocity in the body frame `[u, v, w]`, m/s.
    #[serde(default)]
    pub dvl_velocity: Option<Stream>,
    /// Beam / altimeter slant ranges, m (e.g. `["beam0", "beam1", "beam2", "beam3"]`).
    #[serde(default)]
    pub ranges: Option<Stream>,
    /// The mounting direction of each `ranges` column: a unit vector in the body frame (FRD for
    /// an NED run, FLU for an ENU run), in column order. Absent: by column name, `beam0` …
    /// `beam3` the Janus DVL of the simulator and of the Desistek SAGA in UUV Simulator (30° from
    /// body z at azimuths 45°, 135°, 225°, 315° from body x towards body y), `altimeter` body z;
    /// other columns have no direction and give no soundings. See `server/README.md`, "Soundings".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beam_directions: Option<Vec<[f64; 3]>>,
    /// Attitude `[roll, pitch, yaw]`, rad.
    #[serde(default)]
    pub attitude: Option<Stream>,
    /// Measured depth `[depth]`, m (pressure sensor).
    #[serde(default)]
    pub depth: Option<Stream>,
    /// An external position track `[x, y, z]` (e.g. visual SLAM), for the visual-SLAM variant.
    #[serde(default)]
    pub positions: Option<Stream>,
    #[serde(default)]
    pub ground_truth: Option<GroundTruth>,
    /// The vehicle model along the track, when known.
    #[serde(default)]
    pub model: Option<VehicleModel>,
}

/// A batch of samples appended to an open run: the same streams, later times.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RunBatch {
    #[serde(default)]
    pub inputs: Option<Stream>,
    #[serde(default)]
    pub dvl_velocity: Option<Stream>,
    #[serde(default)]
    pub ranges: Option<Stream>,
    #[serde(default)]
    pub attitude: Option<Stream>,
    #[serde(default)]
    pub depth: Option<Stream>,
    #[serde(default)]
    pub positions: Option<Stream>,
    #[serde(default)]
    pub ground_truth: Option<GroundTruth>,
}

/// A run that cannot be accepted: the field path and the reason.
#[derive(Clone, Debug, PartialEq, Error)]
#[error("{field}: {reason}")]
pub struct RunError {
    pub field: String,
    pub reason: String,
}

impl RunError {
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        RunError { field: field.into(), reason: reason.into() }
    }
}

impl Run {
    fn streams(&self) -> Vec<(&'static str, &Stream)> {
        let mut v: Vec<(&'static str, &Stream)> = Vec::new();
        let opt = [
            ("inputs", &self.inputs),
            ("dvl_velocity", &self.dvl_velocity),
            ("ranges", &self.ranges),
            ("attitude", &self.attitude),
            ("depth", &self.depth),
            ("positions", &self.positions),
        ];
        for (name, s) in opt {
            if let Some(s) = s {
                v.push((name, s));
            }
        }
        if let Some(gt) = &self.ground_truth {
            for (name, s) in [
                ("ground_truth.position", &gt.position),
                ("ground_truth.attitude", &gt.attitude),
                ("ground_truth.ranges", &gt.ranges),
                ("ground_truth.seabed", &gt.seabed),
                ("ground_truth.current", &gt.current),
            ] {
                if let Some(s) = s {
                    v.push((name, s));
                }
            }
        }
        v
    }

    /// Total number of samples over all streams (for size limits).
    pub fn sample_count(&self) -> usize {
        self.streams().iter().map(|(_, s)| s.len() * s.columns.len().max(1)).sum()
    }

    /// Check every stream and the model's shapes.
    pub fn validate(&self) -> Result<(), RunError> {
        if self.name.trim().is_empty() {
            return Err(RunError::new("name", "must not be empty"));
        }
        for (name, s) in self.streams() {
            s.validate(name)?;
        }
        for (name, s, n) in [("dvl_velocity", &self.dvl_velocity, 3), ("attitude", &self.attitude, 3), ("positions", &self.positions, 3)] {
            if let Some(s) = s {
                if s.columns.len() != n {
                    return Err(RunError::new(format!("{name}.columns"), format!("must have {n} columns, found {}", s.columns.len())));
                }
            }
        }
        if let Some(o) = &self.origin {
            o.validate("origin")?;
        }
        if let Some(b) = &self.beam_directions {
            self.validate_beam_directions(b)?;
        }
        if self.inputs.is_some() && self.input_kind.is_none() {
            return Err(RunError::new("input_kind", "required when `inputs` is given (velocity_command or thruster_command)"));
        }
        self.validate_model()
    }

    /// One unit vector per `ranges` column, pointing below the horizontal.
    fn validate_beam_directions(&self, b: &[[f64; 3]]) -> Result<(), RunError> {
        let columns = self.ranges.as_ref().map(|r| r.columns.len()).ok_or_else(|| RunError::new("beam_directions", "given without `ranges`"))?;
        if b.len() != columns {
            return Err(RunError::new("beam_directions", format!("has {} directions for {columns} `ranges` columns (one per column, in order)", b.len())));
        }
        let down = if self.frame == Frame::Ned { 1.0 } else { -1.0 };
        for (i, d) in b.iter().enumerate() {
            let norm = d.iter().map(|v| v * v).sum::<f64>().sqrt();
            if !(d.iter().all(|v| v.is_finite()) && (norm - 1.0).abs() <= 1e-6) {
                return Err(RunError::new(format!("beam_directions[{i}]"), format!("must be a unit vector (its norm is {norm})")));
            }
            if !(d[2] * down > 0.0) {
                return Err(RunError::new(format!("beam_directions[{i}]"), "must point below the body's horizontal plane (z > 0 in FRD, z < 0 in FLU)"));
            }
        }
        Ok(())
    }

    /// Check the model's shapes (part of [`Run::validate`]).
    pub fn validate_model(&self) -> Result<(), RunError> {
        if let Some(m) = &self.model {
            let n_x = m.states.len();
            if m.velocity_frame == estimator::sysid::VelocityFrame::Body && n_x != 6 {
                return Err(RunError::new("model.states", format!("a body-frame model has the 6 states [x y z vx vy vz], found {n_x}")));
            }
            let n_u = m.inputs.len();
            if !(m.dt.is_finite() && m.dt > 0.0) {
                return Err(RunError::new("model.dt", "must be a positive number of seconds"));
            }
            if m.A.len() != n_x || m.A.iter().any(|r| r.len() != n_x) {
                return Err(RunError::new("model.A", format!("must be {n_x}x{n_x} (one row per state)")));
            }
            if m.B.len() != n_x || m.B.iter().any(|r| r.len() != n_u) {
                return Err(RunError::new("model.B", format!("must be {n_x}x{n_u} (states x inputs)")));
            }
            if m.A.iter().chain(m.B.iter()).flatten().any(|v| !v.is_finite()) {
                return Err(RunError::new("model", "A and B must be finite"));
            }
        }
        Ok(())
    }

    /// Append a batch of samples (every stream in it must continue the run's stream in time).
    /// Either the whole batch is appended or nothing is.
    pub fn append(&mut self, batch: &RunBatch) -> Result<(), RunError> {
        let mut next = self.clone();
        fn add(dst: &mut Option<Stream>, src: &Option<Stream>, field: &str) -> Result<(), RunError> {
            if let Some(s) = src {
                s.validate(field)?;
                dst.get_or_insert_with(Stream::default).append(s, field)?;
            }
            Ok(())
        }
        add(&mut next.inputs, &batch.inputs, "inputs")?;
        add(&mut next.dvl_velocity, &batch.dvl_velocity, "dvl_velocity")?;
        add(&mut next.ranges, &batch.ranges, "ranges")?;
        add(&mut next.attitude, &batch.attitude, "attitude")?;
        add(&mut next.depth, &batch.depth, "depth")?;
        add(&mut next.positions, &batch.positions, "positions")?;
        if let Some(gt) = &batch.ground_truth {
            let dst = next.ground_truth.get_or_insert_with(GroundTruth::default);
            add(&mut dst.position, &gt.position, "ground_truth.position")?;
            add(&mut dst.attitude, &gt.attitude, "ground_truth.attitude")?;
            add(&mut dst.ranges, &gt.ranges, "ground_truth.ranges")?;
            add(&mut dst.seabed, &gt.seabed, "ground_truth.seabed")?;
            add(&mut dst.current, &gt.current, "ground_truth.current")?;
        }
        next.validate()?;
        *self = next;
        Ok(())
    }
}
