//! A synthetic straight run, shared by the problem-builder, seabed-grid and survey tests: a
//! vehicle 5 m deep at 1 m/s north over a known seabed profile, its closed-loop model, and the
//! run itself ([`StraightRun`]).

use sdpgd_server::runs::{Frame, GroundTruth, InputKind, Run, Stream, VehicleModel};

pub const DEPTH: f64 = 5.0;
pub const SPEED: f64 = 1.0;

/// Seabed z (NED, down) under x; the beam is vertical, so range = seabed − vehicle depth.
pub fn seabed(x: f64) -> f64 {
    10.0 + 0.5 * (0.3 * x).sin() + 0.02 * x
}
pub fn range_at(t: f64) -> f64 {
    seabed(SPEED * t) - DEPTH
}

pub fn times(rate: f64, duration: f64) -> Vec<f64> {
    let n = (duration * rate).round() as usize;
    (0..n).map(|k| k as f64 / rate).collect()
}

/// The closed-loop grey-box model at dt: v_{k+1} = 0.8 v_k + 0.2 u (steady state v = u).
pub fn model(dt: f64) -> VehicleModel {
    let mut a = vec![vec![0.0; 6]; 6];
    let mut b = vec![vec![0.0; 3]; 6];
    for i in 0..3 {
        a[i][i] = 1.0;
        a[i][3 + i] = dt;
        a[3 + i][3 + i] = 0.8;
    }
    b[3][0] = 0.2; // surge command → vx (heading north)
    b[5][1] = 0.2; // heave command → vz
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

/// cos α of the slanted beams: their slant range is 1.2 × the vertical range, so on this seabed
/// (which varies along x only) a beam α = acos(1/1.2) ≈ 33.6° off vertical across the track
/// meets the seabed at the depth under the track, r·tan α ≈ 3.3 m to the side of it.
pub const BEAM1_COS: f64 = 1.0 / 1.2;

/// A straight run north (x) at [`SPEED`], [`DEPTH`] deep, over [`seabed`]: DVL, ranges and depth
/// at 5 Hz, attitude and commands at 10 Hz, the model [`model`]`(0.5)`, the true ranges. `beam0`
/// is vertical; every other beam's range is 1.2 × its range (a beam [`BEAM1_COS`] off vertical).
#[derive(Clone, Debug)]
pub struct StraightRun {
    pub name: String,
    /// Seconds.
    pub duration: f64,
    /// Range columns `beam0`, `beam1`, ….
    pub beams: usize,
    /// Metres added to every range (a seabed measured that much deeper).
    pub range_offset: f64,
    /// The beam directions given (as an imported vehicle profile gives them), two beams only:
    /// `beam0` vertical, `beam1` towards this side (+1 starboard, −1 port). None: not given.
    pub slant_side: Option<f64>,
    /// The true positions at 20 Hz (x = SPEED·t, y = 0, z = DEPTH) in the ground truth.
    pub true_positions: bool,
}

impl Default for StraightRun {
    /// 30 s, two beams, no offset, no beam directions, true positions.
    fn default() -> Self {
        StraightRun { name: "straight".into(), duration: 30.0, beams: 2, range_offset: 0.0, slant_side: None, true_positions: true }
    }
}

impl StraightRun {
    /// The run.
    pub fn build(&self) -> Run {
        let dur = self.duration;
        let (t_dvl, t_att, t_gt) = (times(5.0, dur), times(10.0, dur), times(20.0, dur));
        let beam_names: Vec<String> = (0..self.beams).map(|b| format!("beam{b}")).collect();
        let names: Vec<&str> = beam_names.iter().map(String::as_str).collect();
        let ranges: Vec<Vec<f64>> = t_dvl
            .iter()
            .map(|&t| (0..self.beams).map(|b| (if b == 0 { 1.0 } else { 1.2 }) * range_at(t) + self.range_offset).collect())
            .collect();
        let beam_directions = self.slant_side.map(|side| {
            assert_eq!(self.beams, 2, "beam directions are given for two beams");
            vec![[0.0, 0.0, 1.0], [0.0, side * (1.0 - BEAM1_COS * BEAM1_COS).sqrt(), BEAM1_COS]]
        });
        let position = self.true_positions.then(|| Stream::new(&["x", "y", "z"], t_gt.clone(), t_gt.iter().map(|&t| vec![SPEED * t, 0.0, DEPTH]).collect()));
        Run {
            name: self.name.clone(),
            frame: Frame::Ned,
            input_kind: Some(InputKind::VelocityCommand),
            inputs: Some(Stream::new(&["surge", "heave", "yaw_rate"], t_att.clone(), t_att.iter().map(|_| vec![SPEED, 0.0, 0.0]).collect())),
            dvl_velocity: Some(Stream::new(&["u", "v", "w"], t_dvl.clone(), t_dvl.iter().map(|_| vec![SPEED, 0.0, 0.0]).collect())),
            ranges: Some(Stream::new(&names, t_dvl.clone(), ranges.clone())),
            attitude: Some(Stream::new(&["roll", "pitch", "yaw"], t_att.clone(), t_att.iter().map(|_| vec![0.0, 0.0, 0.0]).collect())),
            depth: Some(Stream::new(&["depth"], t_dvl.clone(), t_dvl.iter().map(|_| vec![DEPTH]).collect())),
            ground_truth: Some(GroundTruth { position, ranges: Some(Stream::new(&names, t_dvl, ranges)), ..GroundTruth::default() }),
            model: Some(model(0.5)),
            beam_directions,
            ..Run::default()
        }
    }
}
