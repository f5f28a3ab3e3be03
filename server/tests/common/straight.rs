//! A synthetic straight run's ingredients, shared by the problem-builder and seabed-grid tests:
//! a vehicle 5 m deep at 1 m/s north over a known seabed profile, and its closed-loop model.

use sdpgd_server::runs::VehicleModel;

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
