//! Water current: horizontal, world frame, speed and direction each a first-order Gauss–Markov
//! process (Fossen, *Handbook of Marine Craft Hydrodynamics*, §8.3):
//!
//! ```text
//! V_{k+1} = V̄ + (V_k − V̄)·e^{−Δt/τ} + σ_V·√(1 − e^{−2Δt/τ})·ξ_k      (speed, m/s, kept ≥ 0)
//! β_{k+1} = β̄ + (β_k − β̄)·e^{−Δt/τ} + σ_β·√(1 − e^{−2Δt/τ})·ζ_k      (direction, rad from north)
//! ```
//!
//! the exact discretisation, so the stationary standard deviations are σ_V and σ_β at any step.
//! The thesis' runs used 0.2 and 1.2 m/s along +x (with the motion); direction π is against it.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::SimError;

/// Current parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CurrentParams {
    /// Mean speed V̄, m/s (0 = still water).
    pub mean_speed: f64,
    /// Stationary standard deviation of the speed σ_V, m/s.
    pub speed_std: f64,
    /// Mean direction β̄ the water flows **towards**, rad from north (+x) towards east (+y).
    pub mean_direction: f64,
    /// Stationary standard deviation of the direction σ_β, rad.
    pub direction_std: f64,
    /// Correlation time τ, s.
    pub time_constant: f64,
}

impl Default for CurrentParams {
    fn default() -> Self {
        CurrentParams { mean_speed: 0.0, speed_std: 0.0, mean_direction: 0.0, direction_std: 0.0, time_constant: 30.0 }
    }
}

impl CurrentParams {
    /// A current of `speed` m/s along +x (`with_motion`) or −x, with 5 % speed and 3° direction
    /// variability.
    pub fn along_x(speed: f64, with_motion: bool) -> Self {
        CurrentParams {
            mean_speed: speed.abs(),
            speed_std: 0.05 * speed.abs(),
            mean_direction: if with_motion { 0.0 } else { std::f64::consts::PI },
            direction_std: if speed == 0.0 { 0.0 } else { 3f64.to_radians() },
            time_constant: 30.0,
        }
    }

    /// Check the fields.
    pub fn validate(&self, field: &str) -> Result<(), SimError> {
        for (name, v) in [
            ("mean_speed", self.mean_speed),
            ("speed_std", self.speed_std),
            ("direction_std", self.direction_std),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SimError::new(format!("{field}.{name}"), "must be finite and >= 0"));
            }
        }
        if self.mean_speed > 5.0 {
            return Err(SimError::new(format!("{field}.mean_speed"), "must be at most 5 m/s"));
        }
        if !self.mean_direction.is_finite() {
            return Err(SimError::new(format!("{field}.mean_direction"), "must be finite (rad)"));
        }
        if !(self.time_constant.is_finite() && self.time_constant > 0.0) {
            return Err(SimError::new(format!("{field}.time_constant"), "must be a positive number of seconds"));
        }
        Ok(())
    }
}

/// The current's state.
#[derive(Clone, Debug)]
pub struct Current {
    params: CurrentParams,
    speed: f64,
    direction: f64,
}

impl Current {
    /// Start at a draw from the stationary distribution.
    pub fn new(params: &CurrentParams, rng: &mut ChaCha8Rng) -> Self {
        let xi: f64 = rng.sample(StandardNormal);
        let zeta: f64 = rng.sample(StandardNormal);
        Current {
            params: params.clone(),
            speed: (params.mean_speed + params.speed_std * xi).max(0.0),
            direction: params.mean_direction + params.direction_std * zeta,
        }
    }

    /// Advance by `dt` seconds.
    pub fn step(&mut self, dt: f64, rng: &mut ChaCha8Rng) {
        let p = &self.params;
        let a = (-dt / p.time_constant).exp();
        let g = (1.0 - a * a).sqrt();
        let xi: f64 = rng.sample(StandardNormal);
        let zeta: f64 = rng.sample(StandardNormal);
        self.speed = (p.mean_speed + (self.speed - p.mean_speed) * a + p.speed_std * g * xi).max(0.0);
        self.direction = p.mean_direction + (self.direction - p.mean_direction) * a + p.direction_std * g * zeta;
    }

    /// World-frame velocity `[cx, cy, cz]`, m/s (cz = 0).
    pub fn velocity(&self) -> [f64; 3] {
        [self.speed * self.direction.cos(), self.speed * self.direction.sin(), 0.0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn stationary_statistics() {
        let p = CurrentParams { mean_speed: 0.8, speed_std: 0.1, mean_direction: 0.5, direction_std: 0.05, time_constant: 2.0 };
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut c = Current::new(&p, &mut rng);
        let (mut s1, mut s2, mut d1) = (0.0, 0.0, 0.0);
        let n = 200_000;
        for _ in 0..n {
            c.step(0.1, &mut rng);
            s1 += c.speed;
            s2 += c.speed * c.speed;
            d1 += c.direction;
        }
        let mean = s1 / n as f64;
        let std = (s2 / n as f64 - mean * mean).sqrt();
        assert!((mean - 0.8).abs() < 0.01, "mean {mean}");
        assert!((std - 0.1).abs() < 0.01, "std {std}");
        assert!((d1 / n as f64 - 0.5).abs() < 0.01);
    }

    #[test]
    fn zero_current_stays_zero() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut c = Current::new(&CurrentParams::default(), &mut rng);
        for _ in 0..100 {
            c.step(0.01, &mut rng);
        }
        assert_eq!(c.velocity(), [0.0, 0.0, 0.0]);
    }
}
