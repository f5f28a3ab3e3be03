//! Reproducible problems shaped like the thesis' seabed problems, for benchmarks, examples and
//! tests: a straight track at 1 m/s along x sampled at 2 Hz, about 5 m above a smooth seabed.
//!
//! States x = [x y z vx vy vz] (world NED, m and m/s), outputs = rows `x`, `y`, `depth` (the
//! range to the seabed, offset by its first value as the thesis did). The noise settings are the
//! thesis' (method note §8): independent Σ_x = 5·I per step, σ_v = 0.01 m, random-walk prior with
//! Σ_θ0 = Σ_η = I and prior C_k = [1 … 1] on every row.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::problem::{MeasurementNoise, PerStep, Prior, Problem, SdpScaling, StateCovariance};

/// Seabed range profile along the track (m): 5 m plus a smooth terrain of a few harmonics.
pub fn terrain(x: f64, seed: u64) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eab_ed00);
    let mut r = 5.0;
    for h in 1..=4 {
        let amp = rng.random_range(0.05..0.3) / h as f64;
        let phase = rng.random_range(0.0..std::f64::consts::TAU);
        r += amp * (h as f64 * x / 8.0 + phase).sin();
    }
    r
}

/// The thesis-size problem: n_x = 6, n_y = 3 (x, y, depth), `n_t` steps, measurement noise
/// σ = 0.01 m on every row. Deterministic for `seed`.
pub fn thesis_like_problem(seed: u64, n_t: usize) -> Problem {
    rows_problem(seed, n_t, 0.01, 3)
}

/// The depth row alone (n_y = 1) with range noise `sigma` (m).
pub fn depth_problem(seed: u64, n_t: usize, sigma: f64) -> Problem {
    rows_problem(seed, n_t, sigma, 1)
}

fn rows_problem(seed: u64, n_t: usize, sigma: f64, n_y: usize) -> Problem {
    let dt = 0.5;
    let n_x = 6;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, sigma.max(1e-300)).expect("finite σ");
    let nominal_state = Mat::from_fn(n_t, n_x, |k, j| match j {
        0 => k as f64 * dt,
        2 => 5.0,
        3 => 1.0,
        _ => 0.0,
    });
    let r0 = terrain(0.0, seed);
    let mut measurements = Mat::zeros(n_t, n_y);
    for k in 0..n_t {
        let x = k as f64 * dt;
        let truth = [x, 0.0, terrain(x, seed) - r0];
        let rows: &[usize] = if n_y == 1 { &[2] } else { &[0, 1, 2] };
        for (i, &r) in rows.iter().enumerate() {
            measurements[(k, i)] = truth[r] + if sigma > 0.0 { noise.sample(&mut rng) } else { 0.0 };
        }
    }
    let n_theta = n_y * n_x;
    Problem::new(
        nominal_state,
        measurements,
        MeasurementNoise::Blocks(PerStep::Constant(Mat::from_fn(n_y, n_y, |i, j| if i == j { 1e-4 } else { 0.0 }))),
        StateCovariance::Independent { blocks: PerStep::Constant(Mat::from_fn(n_x, n_x, |i, j| if i == j { 5.0 } else { 0.0 })) },
        Prior::random_walk(n_t, &vec![1.0; n_theta], &vec![0.0; n_theta], Mat::identity(n_theta, n_theta), Mat::identity(n_theta, n_theta)),
        false,
        SdpScaling::default(),
    )
    .expect("the scenario is valid by construction")
}

/// Which state-covariance model [`survey_line_problem`] uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SurveyCovariance {
    /// Independent Σ_x = 5·I per step.
    Independent,
    /// Propagated: Σ_x0 = 5·I, A = [[I, I], [0, I]], Σ_w = 0.1·I.
    Propagated,
}

/// One output row of a diagonal survey line (the SDP benchmarks' and the memory probe's
/// problem): nominal state [x, y, z, vx, vy, vz] = [1.5 t, 0.2 t, 10 + 0.5 sin 0.05t, 1.5, 0.2,
/// 0.025 cos 0.05t] at t = k, and the measurement of row 0 (x), 1 (y) or 2 (the range to a seabed
/// at depth 30 + 2 sin(0.05 x)), with N(0, 0.01²) noise; thesis settings otherwise (σ_v = 0.01,
/// random-walk prior C_0 = [1 … 1], Σ_θ0 = Σ_η = I). Deterministic for `seed`.
pub fn survey_line_problem(seed: u64, n_t: usize, row: usize, covariance: SurveyCovariance) -> Problem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n_x = 6;
    let nominal_state = Mat::from_fn(n_t, n_x, |k, j| {
        let t = k as f64;
        match j {
            0 => 1.5 * t,
            1 => 0.2 * t,
            2 => 10.0 + 0.5 * (0.05 * t).sin(),
            3 => 1.5,
            4 => 0.2,
            _ => 0.025 * (0.05 * t).cos(),
        }
    });
    let measurements = Mat::from_fn(n_t, 1, |k, _| {
        let e: f64 = rand_distr::StandardNormal.sample(&mut rng);
        let truth = match row {
            0 => nominal_state[(k, 0)],
            1 => nominal_state[(k, 1)],
            _ => 30.0 + 2.0 * (0.05 * nominal_state[(k, 0)]).sin() - nominal_state[(k, 2)],
        };
        truth + 0.01 * e
    });
    let eye = |n: usize, s: f64| Mat::from_fn(n, n, |i, j| if i == j { s } else { 0.0 });
    let state_covariance = match covariance {
        SurveyCovariance::Independent => StateCovariance::Independent { blocks: PerStep::Constant(eye(n_x, 5.0)) },
        SurveyCovariance::Propagated => StateCovariance::Propagated {
            transition: PerStep::Constant(Mat::from_fn(n_x, n_x, |i, j| if i == j || j == i + 3 { 1.0 } else { 0.0 })),
            initial: eye(n_x, 5.0),
            process_noise: PerStep::Constant(eye(n_x, 0.1)),
        },
    };
    Problem::new(
        nominal_state,
        measurements,
        MeasurementNoise::Blocks(PerStep::Constant(eye(1, 1e-4))),
        state_covariance,
        Prior::random_walk(n_t, &[1.0; 6], &[0.0; 6], eye(n_x, 1.0), eye(n_x, 1.0)),
        false,
        SdpScaling::default(),
    )
    .expect("the scenario is valid by construction")
}
