//! Missions: velocity references over time, from simple guidance on the true state (the
//! simulated vehicle navigates perfectly; what it *records* is noisy).
//!
//! - **straight**: the thesis' runs, constant surge (1 m/s) on a fixed heading at ≈5 m depth;
//! - **lawnmower**: parallel tracks joined by turns (line-of-sight guidance), for gridded maps;
//! - **chirp**: surge, yaw-rate and heave references swept in frequency (linear chirp), for
//!   system identification;
//! - **station**: hold a point in a current (the vehicle can only push along its own x axis, so
//!   it turns towards the point and surges).
//!
//! Depth is held by an outer proportional loop on the heave reference (when `depth_hold`),
//! except in `chirp`, which sweeps heave itself unless depth hold is on.

use serde::{Deserialize, Serialize};

use super::SimError;
use super::vehicle::{VehicleState, VelocityCommand, wrap_angle};

/// A mission.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum Mission {
    /// Constant surge on a fixed heading.
    Straight {
        /// Surge command, m/s.
        speed: f64,
        /// Depth, m.
        depth: f64,
        /// Heading, rad from north.
        heading: f64,
        /// Start position [x, y], m.
        start: [f64; 2],
    },
    /// Parallel tracks along +x, stepping towards +y.
    Lawnmower {
        speed: f64,
        depth: f64,
        /// Length of one track, m.
        track_length: f64,
        /// Distance between tracks, m.
        track_spacing: f64,
        /// Number of tracks.
        tracks: usize,
        start: [f64; 2],
    },
    /// Linear chirps on surge (around `mean_speed`), yaw rate and heave.
    Chirp {
        mean_speed: f64,
        surge_amplitude: f64,
        /// rad/s.
        yaw_rate_amplitude: f64,
        /// m/s (used when depth hold is off).
        heave_amplitude: f64,
        /// Start and end frequencies, Hz.
        f_start: f64,
        f_end: f64,
        depth: f64,
    },
    /// Hold position [x, y] at `depth`.
    Station { position: [f64; 2], depth: f64 },
}

impl Mission {
    /// The thesis' run: 1 m/s along +x at 5 m depth.
    pub fn straight() -> Mission {
        Mission::Straight { speed: 1.0, depth: 5.0, heading: 0.0, start: [0.0, 0.0] }
    }
    /// A lawnmower survey of `tracks` tracks of `track_length` m, `track_spacing` m apart.
    pub fn lawnmower(tracks: usize, track_length: f64, track_spacing: f64) -> Mission {
        Mission::Lawnmower { speed: 1.0, depth: 5.0, track_length, track_spacing, tracks, start: [0.0, 0.0] }
    }
    /// A chirp from 0.02 to 0.5 Hz.
    pub fn chirp() -> Mission {
        Mission::Chirp {
            mean_speed: 0.6,
            surge_amplitude: 0.3,
            yaw_rate_amplitude: 0.15,
            heave_amplitude: 0.1,
            f_start: 0.02,
            f_end: 0.5,
            depth: 5.0,
        }
    }
    /// Station keeping at the origin, 5 m depth.
    pub fn station() -> Mission {
        Mission::Station { position: [0.0, 0.0], depth: 5.0 }
    }

    /// Short name (`straight`, `lawnmower`, `chirp`, `station`).
    pub fn kind(&self) -> &'static str {
        match self {
            Mission::Straight { .. } => "straight",
            Mission::Lawnmower { .. } => "lawnmower",
            Mission::Chirp { .. } => "chirp",
            Mission::Station { .. } => "station",
        }
    }

    /// Check the fields.
    pub fn validate(&self, field: &str) -> Result<(), SimError> {
        let finite = |name: &str, v: f64| {
            if v.is_finite() { Ok(()) } else { Err(SimError::new(format!("{field}.{name}"), "must be finite")) }
        };
        let positive = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 { Ok(()) } else { Err(SimError::new(format!("{field}.{name}"), "must be a positive number")) }
        };
        let depth_ok = |v: f64| {
            if v.is_finite() && (0.0..=200.0).contains(&v) { Ok(()) } else { Err(SimError::new(format!("{field}.depth"), "must be in [0, 200] m")) }
        };
        match self {
            Mission::Straight { speed, depth, heading, start } => {
                finite("speed", *speed)?;
                depth_ok(*depth)?;
                finite("heading", *heading)?;
                finite("start[0]", start[0])?;
                finite("start[1]", start[1])
            }
            Mission::Lawnmower { speed, depth, track_length, track_spacing, tracks, start } => {
                positive("speed", *speed)?;
                depth_ok(*depth)?;
                positive("track_length", *track_length)?;
                positive("track_spacing", *track_spacing)?;
                if *tracks == 0 || *tracks > 1000 {
                    return Err(SimError::new(format!("{field}.tracks"), "must be 1..=1000"));
                }
                finite("start[0]", start[0])?;
                finite("start[1]", start[1])
            }
            Mission::Chirp { mean_speed, surge_amplitude, yaw_rate_amplitude, heave_amplitude, f_start, f_end, depth } => {
                finite("mean_speed", *mean_speed)?;
                finite("surge_amplitude", *surge_amplitude)?;
                finite("yaw_rate_amplitude", *yaw_rate_amplitude)?;
                finite("heave_amplitude", *heave_amplitude)?;
                positive("f_start", *f_start)?;
                positive("f_end", *f_end)?;
                depth_ok(*depth)
            }
            Mission::Station { position, depth } => {
                finite("position[0]", position[0])?;
                finite("position[1]", position[1])?;
                depth_ok(*depth)
            }
        }
    }

    /// Initial state: at rest at the start point, at depth, on the first heading.
    pub fn initial_state(&self) -> VehicleState {
        let (x, y, z, psi) = match self {
            Mission::Straight { depth, heading, start, .. } => (start[0], start[1], *depth, *heading),
            Mission::Lawnmower { depth, start, .. } => (start[0], start[1], *depth, 0.0),
            Mission::Chirp { depth, .. } => (0.0, 0.0, *depth, 0.0),
            Mission::Station { position, depth } => (position[0], position[1], *depth, 0.0),
        };
        VehicleState { eta: [x, y, z, 0.0, 0.0, wrap_angle(psi)], nu: [0.0; 6] }
    }

    fn depth(&self) -> f64 {
        match self {
            Mission::Straight { depth, .. }
            | Mission::Lawnmower { depth, .. }
            | Mission::Chirp { depth, .. }
            | Mission::Station { depth, .. } => *depth,
        }
    }
}

/// Outer depth loop: heave = clamp(gain·(depth − z), ±max_heave).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthHold {
    pub enabled: bool,
    /// 1/s.
    pub gain: f64,
    /// m/s.
    pub max_heave: f64,
}

impl Default for DepthHold {
    fn default() -> Self {
        DepthHold { enabled: true, gain: 0.5, max_heave: 0.3 }
    }
}

/// Guidance state of a mission being flown.
#[derive(Clone, Debug)]
pub struct Guidance {
    mission: Mission,
    depth_hold: DepthHold,
    /// Lawnmower: index of the next waypoint.
    waypoint: usize,
    waypoints: Vec<[f64; 2]>,
}

/// Yaw-rate command towards a heading: r = clamp(k·(ψ_d − ψ), ±r_max).
fn heading_to_rate(desired: f64, psi: f64) -> f64 {
    (0.8 * wrap_angle(desired - psi)).clamp(-0.4, 0.4)
}

impl Guidance {
    pub fn new(mission: &Mission, depth_hold: &DepthHold) -> Self {
        let waypoints = match mission {
            Mission::Lawnmower { track_length, track_spacing, tracks, start, .. } => {
                let mut w = Vec::new();
                for k in 0..*tracks {
                    let y = start[1] + k as f64 * track_spacing;
                    let (a, b) = if k % 2 == 0 { (start[0], start[0] + track_length) } else { (start[0] + track_length, start[0]) };
                    if k > 0 {
                        w.push([a, y]);
                    }
                    w.push([b, y]);
                }
                w
            }
            _ => Vec::new(),
        };
        Guidance { mission: mission.clone(), depth_hold: depth_hold.clone(), waypoint: 0, waypoints }
    }

    /// Whether the mission has nothing more to do (lawnmower: last waypoint reached).
    pub fn finished(&self) -> bool {
        matches!(self.mission, Mission::Lawnmower { .. }) && self.waypoint >= self.waypoints.len()
    }

    /// The velocity command at time `t` for state `s`.
    pub fn command(&mut self, t: f64, s: &VehicleState) -> VelocityCommand {
        let [x, y, z, _, _, psi] = s.eta;
        let held_heave = (self.depth_hold.gain * (self.mission.depth() - z)).clamp(-self.depth_hold.max_heave, self.depth_hold.max_heave);
        let heave = if self.depth_hold.enabled { held_heave } else { 0.0 };
        match &self.mission {
            Mission::Straight { speed, heading, .. } => {
                VelocityCommand { surge: *speed, heave, yaw_rate: heading_to_rate(*heading, psi) }
            }
            Mission::Lawnmower { speed, .. } => {
                while self.waypoint < self.waypoints.len() {
                    let w = self.waypoints[self.waypoint];
                    if ((w[0] - x).powi(2) + (w[1] - y).powi(2)).sqrt() < 1.5 {
                        self.waypoint += 1;
                    } else {
                        break;
                    }
                }
                let Some(w) = self.waypoints.get(self.waypoint) else {
                    return VelocityCommand { surge: 0.0, heave, yaw_rate: 0.0 };
                };
                let bearing = (w[1] - y).atan2(w[0] - x);
                let err = wrap_angle(bearing - psi);
                // Slow down while far off heading (turning on the spot is how this ROV turns).
                let surge = speed * err.cos().max(0.0).powi(2);
                VelocityCommand { surge, heave, yaw_rate: heading_to_rate(bearing, psi) }
            }
            Mission::Chirp { mean_speed, surge_amplitude, yaw_rate_amplitude, heave_amplitude, f_start, f_end, .. } => {
                // Linear chirp over a nominal 120 s sweep, repeating.
                let sweep = 120.0;
                let tau = t.rem_euclid(sweep);
                let phase = std::f64::consts::TAU * (f_start * tau + 0.5 * (f_end - f_start) / sweep * tau * tau);
                let heave = if self.depth_hold.enabled { held_heave } else { heave_amplitude * (phase * 0.7).sin() };
                VelocityCommand {
                    surge: mean_speed + surge_amplitude * phase.sin(),
                    heave,
                    yaw_rate: yaw_rate_amplitude * (phase * 1.3).sin(),
                }
            }
            Mission::Station { position, .. } => {
                let (dx, dy) = (position[0] - x, position[1] - y);
                let dist = (dx * dx + dy * dy).sqrt();
                if dist < 0.3 {
                    return VelocityCommand { surge: 0.0, heave, yaw_rate: 0.0 };
                }
                let bearing = dy.atan2(dx);
                let err = wrap_angle(bearing - psi);
                let surge = (0.5 * dist).min(1.0) * err.cos().max(0.0);
                VelocityCommand { surge, heave, yaw_rate: heading_to_rate(bearing, psi) }
            }
        }
    }
}
