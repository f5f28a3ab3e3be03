//! Sensors, each with its own rate and noise, sampled from the true trajectory.
//!
//! - **DVL** (default 6.67 Hz): body velocity over ground `[u, v, w]` with white noise, invalid
//!   (`null`) when fewer than three beams return, as a real DVL reports; and four slanted beams
//!   in a Janus configuration, each `beam_angle` (30°) from the body z axis at azimuths 45°,
//!   135°, 225°, 315° from body x, ray-cast against the seabed, plus a downward **altimeter**
//!   beam along body z sampled with them. Range noise is N(0, σ) (`range_std`, the thesis' η(0, σ)
//!   levels 0.01, 0.1, 0.5, 1.0 m); a beam that does not return within `max_range` is `null`
//!   (the `+Inf` of a recording), and each range drops out with `dropout_probability`.
//! - **IMU** attitude (50 Hz): roll, pitch, yaw plus N(0, `attitude_std`) (bags: ≈1e-4 rad).
//! - **Depth** (pressure) sensor (10 Hz): z plus N(0, `depth_std`).
//! - **Visual SLAM** positions (10 Hz): the true position plus a slow drift (a constant drift
//!   velocity of `drift_rate` m/s in a random horizontal direction plus a small random walk),
//!   white noise, and in murky water (`turbidity` 0..1) outliers and lost frames.
//!
//! All sensors sit at the body origin (lever arms neglected; documented simplification).

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::SimError;
use super::seabed::Seabed;
use super::vehicle::{rotate, rotation};

/// Sensor parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorParams {
    /// DVL rate, Hz (bags: 6.67 Hz).
    pub dvl_rate_hz: f64,
    /// DVL velocity noise standard deviation, m/s.
    pub dvl_velocity_std: f64,
    /// Beam angle from the body z axis, degrees (Janus: 30°).
    pub beam_angle_deg: f64,
    /// Beam azimuths from body x towards body y, degrees.
    pub beam_azimuths_deg: [f64; 4],
    /// Record the downward altimeter as a fifth range column (`altimeter`).
    pub altimeter: bool,
    /// Range noise σ, m (all range columns).
    pub range_std: f64,
    /// Probability that one range sample is lost (`null`).
    pub dropout_probability: f64,
    /// Largest range that returns, m.
    pub max_range: f64,
    /// IMU attitude rate, Hz.
    pub imu_rate_hz: f64,
    /// Attitude noise standard deviation, rad.
    pub attitude_std: f64,
    /// Depth sensor rate, Hz.
    pub depth_rate_hz: f64,
    /// Depth noise standard deviation, m.
    pub depth_std: f64,
    /// Record visual-SLAM positions.
    pub slam: bool,
    /// Visual-SLAM rate, Hz.
    pub slam_rate_hz: f64,
    /// Visual-SLAM drift speed, m/s (≈0.007 in the thesis' comparison).
    pub slam_drift_rate: f64,
    /// Visual-SLAM white noise per axis, m.
    pub slam_noise_std: f64,
    /// Water turbidity 0 (clear) .. 1 (murky): outliers with probability 0.05·turbidity, lost
    /// frames with probability 0.1·turbidity.
    pub turbidity: f64,
    /// Standard deviation of a visual-SLAM outlier jump per axis, m.
    pub slam_outlier_std: f64,
}

impl Default for SensorParams {
    fn default() -> Self {
        SensorParams {
            dvl_rate_hz: 6.67,
            dvl_velocity_std: 0.005,
            beam_angle_deg: 30.0,
            beam_azimuths_deg: [45.0, 135.0, 225.0, 315.0],
            altimeter: true,
            range_std: 0.0,
            dropout_probability: 0.005,
            max_range: 40.0,
            imu_rate_hz: 50.0,
            attitude_std: 1e-4,
            depth_rate_hz: 10.0,
            depth_std: 0.01,
            slam: true,
            slam_rate_hz: 10.0,
            slam_drift_rate: 0.007,
            slam_noise_std: 0.02,
            turbidity: 0.2,
            slam_outlier_std: 2.0,
        }
    }
}

impl SensorParams {
    /// Check the fields.
    pub fn validate(&self, field: &str) -> Result<(), SimError> {
        for (name, v) in [
            ("dvl_rate_hz", self.dvl_rate_hz),
            ("imu_rate_hz", self.imu_rate_hz),
            ("depth_rate_hz", self.depth_rate_hz),
            ("slam_rate_hz", self.slam_rate_hz),
            ("max_range", self.max_range),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SimError::new(format!("{field}.{name}"), "must be a positive number"));
            }
        }
        for (name, v) in [
            ("dvl_velocity_std", self.dvl_velocity_std),
            ("range_std", self.range_std),
            ("attitude_std", self.attitude_std),
            ("depth_std", self.depth_std),
            ("slam_drift_rate", self.slam_drift_rate),
            ("slam_noise_std", self.slam_noise_std),
            ("slam_outlier_std", self.slam_outlier_std),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::new(format!("{field}.{name}"), "must be finite and >= 0"));
            }
        }
        if !(self.beam_angle_deg.is_finite() && self.beam_angle_deg >= 0.0 && self.beam_angle_deg < 80.0) {
            return Err(SimError::new(format!("{field}.beam_angle_deg"), "must be in [0, 80) degrees"));
        }
        if let Some(i) = self.beam_azimuths_deg.iter().position(|a| !a.is_finite()) {
            return Err(SimError::new(format!("{field}.beam_azimuths_deg[{i}]"), "must be finite"));
        }
        for (name, v) in [("dropout_probability", self.dropout_probability), ("turbidity", self.turbidity)] {
            if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                return Err(SimError::new(format!("{field}.{name}"), "must be in [0, 1]"));
            }
        }
        Ok(())
    }

    /// Beam unit vectors in the body frame: the four Janus beams, then the altimeter if on.
    pub fn beam_directions(&self) -> Vec<[f64; 3]> {
        let (sa, ca) = self.beam_angle_deg.to_radians().sin_cos();
        let mut v: Vec<[f64; 3]> = self
            .beam_azimuths_deg
            .iter()
            .map(|az| {
                let (s, c) = az.to_radians().sin_cos();
                [sa * c, sa * s, ca]
            })
            .collect();
        if self.altimeter {
            v.push([0.0, 0.0, 1.0]);
        }
        v
    }

    /// Column names of the range stream.
    pub fn range_columns(&self) -> Vec<String> {
        let mut c: Vec<String> = (0..4).map(|i| format!("beam{i}")).collect();
        if self.altimeter {
            c.push("altimeter".into());
        }
        c
    }
}

/// Noise-free slant ranges of every beam from pose (position, attitude).
pub fn true_ranges(params: &SensorParams, seabed: &Seabed, position: [f64; 3], attitude: [f64; 3]) -> Vec<Option<f64>> {
    let r = rotation(attitude[0], attitude[1], attitude[2]);
    params.beam_directions().into_iter().map(|b| seabed.ray_cast(position, rotate(&r, b), params.max_range)).collect()
}

/// One draw of N(0, 1).
pub fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample(StandardNormal)
}

/// A measured range from a true one: noise, dropouts; `None` stays `None`.
pub fn measure_range(params: &SensorParams, truth: Option<f64>, rng: &mut ChaCha8Rng) -> Option<f64> {
    // Draw both numbers every time so one beam's dropout does not shift the others' noise.
    let noise = gauss(rng);
    let lost = rng.random::<f64>() < params.dropout_probability;
    match truth {
        Some(r) if !lost => Some(r + params.range_std * noise),
        _ => None,
    }
}

/// Visual-SLAM drift and outlier generator.
#[derive(Clone, Debug)]
pub struct SlamTracker {
    drift: [f64; 3],
    drift_velocity: [f64; 3],
}

impl SlamTracker {
    /// A tracker whose drift heads in a random horizontal direction at `drift_rate`.
    pub fn new(params: &SensorParams, rng: &mut ChaCha8Rng) -> Self {
        let angle = rng.random::<f64>() * std::f64::consts::TAU;
        SlamTracker {
            drift: [0.0; 3],
            drift_velocity: [params.slam_drift_rate * angle.cos(), params.slam_drift_rate * angle.sin(), 0.0],
        }
    }

    /// Advance the drift by `dt` and measure `position`; `None` for a lost frame. The second
    /// value says whether the sample is an outlier.
    pub fn measure(&mut self, params: &SensorParams, position: [f64; 3], dt: f64, rng: &mut ChaCha8Rng) -> (Option<[f64; 3]>, bool) {
        let walk = 0.1 * params.slam_drift_rate * dt.sqrt();
        for i in 0..3 {
            self.drift[i] += self.drift_velocity[i] * dt + walk * gauss(rng);
        }
        let noise = [gauss(rng), gauss(rng), gauss(rng)];
        let jump = [gauss(rng), gauss(rng), gauss(rng)];
        let u_outlier = rng.random::<f64>();
        let u_lost = rng.random::<f64>();
        if u_lost < 0.1 * params.turbidity {
            return (None, false);
        }
        let outlier = u_outlier < 0.05 * params.turbidity;
        let p = [0, 1, 2].map(|i| {
            position[i] + self.drift[i] + params.slam_noise_std * noise[i] + if outlier { params.slam_outlier_std * jump[i] } else { 0.0 }
        });
        (Some(p), outlier)
    }
}

/// Signal-to-noise ratio in dB of ranges `truth` under white noise σ:
/// (power: 10·log₁₀(mean r² / σ²), variation: 10·log₁₀(var r / σ²)); `None` for σ = 0 or no data.
pub fn snr_db(truth: &[f64], sigma: f64) -> (Option<f64>, Option<f64>) {
    let v: Vec<f64> = truth.iter().copied().filter(|x| x.is_finite()).collect();
    if sigma <= 0.0 || v.len() < 2 {
        return (None, None);
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let power = v.iter().map(|x| x * x).sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    let s2 = sigma * sigma;
    let db = |p: f64| (p > 0.0).then(|| 10.0 * (p / s2).log10());
    (db(power), db(var))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn janus_beams_are_unit_and_slanted() {
        let p = SensorParams::default();
        let b = p.beam_directions();
        assert_eq!(b.len(), 5);
        for d in &b[..4] {
            let norm: f64 = d.iter().map(|x| x * x).sum::<f64>();
            assert!((norm - 1.0).abs() < 1e-14);
            assert!((d[2] - 30f64.to_radians().cos()).abs() < 1e-14);
        }
        let sum: Vec<f64> = (0..2).map(|i| b[..4].iter().map(|d| d[i]).sum::<f64>()).collect();
        assert!(sum.iter().all(|s| s.abs() < 1e-14), "Janus beams cancel horizontally");
    }

    #[test]
    fn snr_of_known_signal() {
        let truth = vec![2.0; 10];
        let (p, v) = snr_db(&truth, 0.2);
        assert!((p.unwrap() - 20.0).abs() < 1e-12);
        assert!(v.is_none(), "constant signal has no variation");
        assert_eq!(snr_db(&truth, 0.0), (None, None));
    }

    #[test]
    fn range_noise_has_requested_std() {
        let p = SensorParams { range_std: 0.5, dropout_probability: 0.0, ..Default::default() };
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 50_000;
        let e: Vec<f64> = (0..n).map(|_| measure_range(&p, Some(4.0), &mut rng).unwrap() - 4.0).collect();
        let std = (e.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt();
        assert!((std - 0.5).abs() < 0.01, "{std}");
        assert_eq!(measure_range(&p, None, &mut rng), None);
    }
}
