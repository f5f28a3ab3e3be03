//! Seeded generators of test problems and a finite-difference gradient check.
//!
//! Everything here is deterministic: the same seed gives the same problem bit for bit
//! (ChaCha8 streams, no global state). Used by the unit tests, integration tests and benches of
//! every stage.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::problem::{LinearSystem, MeasurementNoise, PerStep, Prior, Problem, SdpScaling, StateCovariance};

/// Which state-covariance model [`random_problem`] generates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CovarianceKind {
    /// [`StateCovariance::Independent`] with per-step (varying) SPD blocks.
    Independent,
    /// [`StateCovariance::Propagated`] with random A_k of spectral radius < 1 (varying per step).
    Propagated,
    /// [`StateCovariance::Dense`]: a dense SPD (n_T·n_x)² matrix with correlations between steps.
    Dense,
}

/// Which prior [`random_problem`] generates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PriorKind {
    /// [`Prior::RandomWalk`] with a varying mean and per-step SPD step covariances.
    RandomWalk,
    /// [`Prior::Dense`] with a dense SPD covariance over the whole horizon.
    Dense,
}

/// Shape and structure of a random problem.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RandomProblemSpec {
    /// Horizon n_T (≥ 1).
    pub n_t: usize,
    /// State dimension n_x (≥ 1).
    pub n_x: usize,
    /// Number of outputs n_y (≥ 1).
    pub n_y: usize,
    /// State-covariance model.
    pub covariance: CovarianceKind,
    /// Prior model.
    pub prior: PriorKind,
    /// Whether the problem estimates a constant output bias.
    pub bias: bool,
    /// Probability that each scalar measurement is NaN (missing). At least one sample is always
    /// kept observed, so the problem stays valid.
    pub missing_fraction: f64,
}

impl Default for RandomProblemSpec {
    fn default() -> Self {
        RandomProblemSpec {
            n_t: 5,
            n_x: 3,
            n_y: 2,
            covariance: CovarianceKind::Independent,
            prior: PriorKind::RandomWalk,
            bias: false,
            missing_fraction: 0.0,
        }
    }
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

/// A well-conditioned SPD n×n matrix: scale·(G Gᵀ/n + I)·½ with G standard normal.
/// Exactly symmetric (each entry and its mirror are the same sum in the same order).
fn random_spd(rng: &mut ChaCha8Rng, n: usize, scale: f64) -> Mat<f64> {
    let g = Mat::from_fn(n, n, |_, _| normal(rng));
    Mat::from_fn(n, n, |i, j| {
        let mut s = 0.0;
        for l in 0..n {
            s += g[(i.min(j), l)] * g[(i.max(j), l)];
        }
        scale * 0.5 * (s / n as f64 + if i == j { 1.0 } else { 0.0 })
    })
}

/// A random n×n matrix with spectral norm (hence spectral radius) at most `radius` < 1.
fn random_stable(rng: &mut ChaCha8Rng, n: usize, radius: f64) -> Mat<f64> {
    let g = Mat::from_fn(n, n, |_, _| normal(rng));
    // Frobenius norm bounds the spectral norm.
    let mut fro = 0.0;
    for j in 0..n {
        for i in 0..n {
            fro += g[(i, j)] * g[(i, j)];
        }
    }
    let s = radius / fro.sqrt().max(1e-12);
    Mat::from_fn(n, n, |i, j| s * g[(i, j)])
}

/// A random valid [`Problem`] with the requested structure (seeded, deterministic).
///
/// Generated: nominal states x̄_k ~ N(0, 1) entrywise; a true θ = μ_θ + 0.3·N(0, 1); a true bias
/// N(0, 1) when `bias`; measurements y_k = C_k x̄_k + b + N(0, 0.5²) with entries NaN with
/// probability `missing_fraction`; SPD covariances of moderate scale (eigenvalues within about
/// a factor 10 of each other): Σ_v,k ≈ 0.2, Σ_x,k ≈ 0.3, Σ_θ0 ≈ 1, Σ_η,k ≈ 0.1 in size.
pub fn random_problem(seed: u64, spec: RandomProblemSpec) -> Problem {
    let RandomProblemSpec { n_t, n_x, n_y, covariance, prior, bias, missing_fraction } = spec;
    assert!(n_t >= 1 && n_x >= 1 && n_y >= 1, "random_problem needs n_t, n_x, n_y >= 1");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n_theta = n_y * n_x;
    let nominal_state = Mat::from_fn(n_t, n_x, |_, _| normal(&mut rng));
    let mean = Mat::from_fn(n_t, n_theta, |_, _| normal(&mut rng));
    let true_theta = Mat::from_fn(n_t, n_theta, |k, a| mean[(k, a)] + 0.3 * normal(&mut rng));
    let true_bias: Vec<f64> = (0..n_y).map(|_| if bias { normal(&mut rng) } else { 0.0 }).collect();
    let mut measurements = Mat::from_fn(n_t, n_y, |k, i| {
        let mut s = true_bias[i];
        for j in 0..n_x {
            s += true_theta[(k, i * n_x + j)] * nominal_state[(k, j)];
        }
        s + 0.5 * normal(&mut rng)
    });
    if missing_fraction > 0.0 {
        for k in 0..n_t {
            for i in 0..n_y {
                if rng.random::<f64>() < missing_fraction {
                    measurements[(k, i)] = f64::NAN;
                }
            }
        }
        // Keep at least one observed sample.
        let any = (0..n_t).any(|k| (0..n_y).any(|i| measurements[(k, i)].is_finite()));
        if !any {
            measurements[(0, 0)] = true_bias[0] + 0.5 * normal(&mut rng);
        }
    }
    let measurement_noise = MeasurementNoise::Blocks(PerStep::Varying(
        (0..n_t).map(|_| random_spd(&mut rng, n_y, 0.2)).collect(),
    ));
    let state_covariance = match covariance {
        CovarianceKind::Independent => StateCovariance::Independent {
            blocks: PerStep::Varying((0..n_t).map(|_| random_spd(&mut rng, n_x, 0.3)).collect()),
        },
        CovarianceKind::Propagated => StateCovariance::Propagated {
            transition: PerStep::Varying((0..n_t - 1).map(|_| random_stable(&mut rng, n_x, 0.9)).collect()),
            initial: random_spd(&mut rng, n_x, 0.3),
            process_noise: PerStep::Varying((0..n_t - 1).map(|_| random_spd(&mut rng, n_x, 0.1)).collect()),
        },
        CovarianceKind::Dense => {
            // Correlated between steps: K = ½(G Gᵀ/n) + ½ I, n = n_T·n_x, times 0.3.
            StateCovariance::Dense(random_spd(&mut rng, n_t * n_x, 0.3))
        }
    };
    let prior = match prior {
        PriorKind::RandomWalk => Prior::RandomWalk {
            mean,
            initial_cov: random_spd(&mut rng, n_theta, 1.0),
            step_cov: PerStep::Varying((0..n_t - 1).map(|_| random_spd(&mut rng, n_theta, 0.1)).collect()),
        },
        PriorKind::Dense => {
            let mut v = Vec::with_capacity(n_t * n_theta);
            for k in 0..n_t {
                for a in 0..n_theta {
                    v.push(mean[(k, a)]);
                }
            }
            Prior::Dense { mean: v, cov: random_spd(&mut rng, n_t * n_theta, 1.0) }
        }
    };
    Problem::new(
        nominal_state,
        measurements,
        measurement_noise,
        state_covariance,
        prior,
        bias,
        SdpScaling::default(),
    )
    .expect("random_problem generates valid problems")
}

/// The synthetic example of the SDP-GD authors, with a drifting output map.
///
/// System (dt = 0.1): A = [[0.7,0.25,0],[0,0.5,0],[0,0.25,0.7]], B = [0,1,1]ᵀ,
/// x̄_0 = μ_x0 = [1, 0.5, 2], input u_k = sin(k·dt) + 1. Two outputs.
///
/// True output map: a random walk C_{k+1} = C_k + 0.05·N(0, I) entrywise from
/// C_0 = [[5,1.5,2],[3,4.5,3.5]].
///
/// Noise (propagated covariance model): Σ_x0 = 10⁻⁴·I, Σ_w = 10⁻⁵·I, Σ_v = 0.01·I (σ_v = 0.1),
/// so C Σ_x Cᵀ stays below Σ_v and the data inform C_k mostly through C_k x̄_k;
/// the data are simulated with these: x_0 ~ N(μ_x0, Σ_x0), x_{k+1} = A x_k + B u_k + w_k,
/// y_k = C_k x_k + v_k.
///
/// Prior (random walk): mean C_0 at every step, Σ_θ0 = 0.1·I, Σ_η = 0.05²·I (the true drift),
/// no bias.
///
/// Returns the problem and the true θ (time-major, C_k row-major, n_T·6 entries).
pub fn synthetic_example(seed: u64, n_t: usize) -> (Problem, Vec<f64>) {
    const DRIFT: f64 = 0.05;
    assert!(n_t >= 1, "synthetic_example needs n_t >= 1");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (n_x, n_y) = (3usize, 2usize);
    let n_theta = n_x * n_y;
    let dt = 0.1;
    let a = Mat::from_fn(3, 3, |i, j| [[0.7, 0.25, 0.0], [0.0, 0.5, 0.0], [0.0, 0.25, 0.7]][i][j]);
    let b = Mat::from_fn(3, 1, |i, _| [0.0, 1.0, 1.0][i]);
    let x0 = [1.0, 0.5, 2.0];
    let inputs = Mat::from_fn(n_t, 1, |k, _| (k as f64 * dt).sin() + 1.0);
    let system = LinearSystem { A: PerStep::Constant(a.clone()), B: PerStep::Constant(b.clone()), dt };
    let nominal_state = system.nominal_state(&x0, &inputs).expect("synthetic system is consistent");
    let c0 = [5.0, 1.5, 2.0, 3.0, 4.5, 3.5];
    let mut true_theta = Vec::with_capacity(n_t * n_theta);
    let mut c = c0;
    for k in 0..n_t {
        if k > 0 {
            for v in c.iter_mut() {
                *v += DRIFT * normal(&mut rng);
            }
        }
        true_theta.extend_from_slice(&c);
    }
    let (sx0, sw, sv): (f64, f64, f64) = (1e-4, 1e-5, 0.01);
    // Simulate the true state and the measurements.
    let mut x: Vec<f64> = x0.iter().map(|&m| m + sx0.sqrt() * normal(&mut rng)).collect();
    let mut measurements = Mat::zeros(n_t, n_y);
    for k in 0..n_t {
        for i in 0..n_y {
            let mut s = 0.0;
            for j in 0..n_x {
                s += true_theta[k * n_theta + i * n_x + j] * x[j];
            }
            measurements[(k, i)] = s + sv.sqrt() * normal(&mut rng);
        }
        let mut next = vec![0.0; n_x];
        for i in 0..n_x {
            let mut s = b[(i, 0)] * inputs[(k, 0)];
            for j in 0..n_x {
                s += a[(i, j)] * x[j];
            }
            next[i] = s + sw.sqrt() * normal(&mut rng);
        }
        x = next;
    }
    let eye = |n: usize, s: f64| Mat::from_fn(n, n, |i, j| if i == j { s } else { 0.0 });
    let prior = Prior::random_walk(n_t, &c0, &[0.0; 6], eye(n_theta, 0.1), eye(n_theta, DRIFT * DRIFT));
    let problem = Problem::new(
        nominal_state,
        measurements,
        MeasurementNoise::Blocks(PerStep::Constant(eye(n_y, sv))),
        StateCovariance::Propagated {
            transition: PerStep::Constant(a),
            initial: eye(n_x, sx0),
            process_noise: PerStep::Constant(eye(n_x, sw)),
        },
        prior,
        false,
        SdpScaling::default(),
    )
    .expect("synthetic example is valid");
    (problem, true_theta)
}

/// A seabed-depth-like single-output problem for benchmarks: n_x = 6, n_y = 1, independent
/// covariance model, random-walk prior (the thesis' structure).
///
/// Nominal state x̄_k = [1, 2 sin(0.01k), 2 cos(0.013k), sin(0.05k + 1), 0.5 cos(0.002k), 0.3 sin(0.1k)]
/// (smooth, like a vehicle track); true C_k a random walk from [20, 1, 1, 1, 1, 1] with step
/// 0.01·N(0, I); y_k = C_k x̄_k + 0.01·N(0, 1). Model: Σ_x,k = 10⁻³·I, Σ_v = 10⁻⁴,
/// prior mean [20, 1, 1, 1, 1, 1] at every step, Σ_θ0 = I, Σ_η = 10⁻⁴·I (all constant).
pub fn depth_like_problem(seed: u64, n_t: usize) -> Problem {
    assert!(n_t >= 1, "depth_like_problem needs n_t >= 1");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n_x = 6;
    let nominal_state = Mat::from_fn(n_t, n_x, |k, j| {
        let t = k as f64;
        match j {
            0 => 1.0,
            1 => 2.0 * (0.01 * t).sin(),
            2 => 2.0 * (0.013 * t).cos(),
            3 => (0.05 * t + 1.0).sin(),
            4 => 0.5 * (0.002 * t).cos(),
            _ => 0.3 * (0.1 * t).sin(),
        }
    });
    let c0 = [20.0, 1.0, 1.0, 1.0, 1.0, 1.0];
    let mut c = c0;
    let mut measurements = Mat::zeros(n_t, 1);
    for k in 0..n_t {
        if k > 0 {
            for v in c.iter_mut() {
                *v += 0.01 * normal(&mut rng);
            }
        }
        let mut s = 0.0;
        for j in 0..n_x {
            s += c[j] * nominal_state[(k, j)];
        }
        measurements[(k, 0)] = s + 0.01 * normal(&mut rng);
    }
    let eye = |n: usize, s: f64| Mat::from_fn(n, n, |i, j| if i == j { s } else { 0.0 });
    Problem::new(
        nominal_state,
        measurements,
        MeasurementNoise::Blocks(PerStep::Constant(eye(1, 1e-4))),
        StateCovariance::Independent { blocks: PerStep::Constant(eye(n_x, 1e-3)) },
        Prior::random_walk(n_t, &c0, &[0.0; 6], eye(n_x, 1.0), eye(n_x, 1e-4)),
        false,
        SdpScaling::default(),
    )
    .expect("depth_like_problem is valid")
}

/// Largest error between an analytic gradient `g` of `f` at `x` and central differences.
///
/// For each coordinate i, with h_i = rel_step·max(1, |x_i|),
/// fd_i = (f(x + h_i e_i) − f(x − h_i e_i)) / (2 h_i) and the error is
/// |fd_i − g_i| / max(1, |fd_i|, |g_i|) (relative for large entries, absolute for small ones).
/// Returns the maximum over i (0 for an empty x; +∞ if f is not finite at a trial point).
pub fn check_gradient(f: impl Fn(&[f64]) -> f64, g: &[f64], x: &[f64], rel_step: f64) -> f64 {
    assert_eq!(g.len(), x.len(), "check_gradient: g and x must have the same length");
    let mut xp = x.to_vec();
    let mut worst: f64 = 0.0;
    for i in 0..x.len() {
        let h = rel_step * x[i].abs().max(1.0);
        xp[i] = x[i] + h;
        let fp = f(&xp);
        xp[i] = x[i] - h;
        let fm = f(&xp);
        xp[i] = x[i];
        let fd = (fp - fm) / (2.0 * h);
        let err = (fd - g[i]).abs() / 1f64.max(fd.abs()).max(g[i].abs());
        if !err.is_finite() {
            return f64::INFINITY;
        }
        worst = worst.max(err);
    }
    worst
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_problems_are_valid_and_deterministic() {
        for cov in [CovarianceKind::Independent, CovarianceKind::Propagated, CovarianceKind::Dense] {
            for prior in [PriorKind::RandomWalk, PriorKind::Dense] {
                let spec = RandomProblemSpec { n_t: 4, n_x: 2, n_y: 2, covariance: cov, prior, bias: true, missing_fraction: 0.3 };
                let a = random_problem(7, spec);
                let b = random_problem(7, spec);
                assert!(a.validate().is_ok());
                // NaN != NaN, so compare the bit patterns of the measurements.
                for k in 0..4 {
                    for i in 0..2 {
                        assert_eq!(a.measurements[(k, i)].to_bits(), b.measurements[(k, i)].to_bits());
                    }
                }
                assert_eq!(a.prior, b.prior);
                assert_eq!(a.state_covariance, b.state_covariance);
            }
        }
    }

    #[test]
    fn all_missing_keeps_one_sample() {
        let spec = RandomProblemSpec { missing_fraction: 1.0, ..Default::default() };
        let p = random_problem(1, spec);
        assert_eq!(p.n_observed(), 1);
    }

    #[test]
    fn synthetic_example_shapes() {
        let (p, theta) = synthetic_example(3, 50);
        assert_eq!((p.n_t(), p.n_x(), p.n_y()), (50, 3, 2));
        assert_eq!(theta.len(), 50 * 6);
        assert_eq!(&theta[..6], &[5.0, 1.5, 2.0, 3.0, 4.5, 3.5]);
        // The drift is slow: one step moves each entry by about 0.05.
        let max_step = (1..50).flat_map(|k| (0..6).map(move |a| (k, a))).map(|(k, a)| (theta[k * 6 + a] - theta[(k - 1) * 6 + a]).abs()).fold(0.0, f64::max);
        assert!(max_step < 0.25, "max step {max_step}");
    }

    #[test]
    fn check_gradient_detects_errors() {
        let f = |x: &[f64]| x[0] * x[0] * x[1] + x[1].sin();
        let x: [f64; 2] = [1.3, -0.4];
        let g = [2.0 * x[0] * x[1], x[0] * x[0] + x[1].cos()];
        assert!(check_gradient(f, &g, &x, 1e-6) < 1e-7);
        let wrong = [g[0], g[1] * 1.01];
        assert!(check_gradient(f, &wrong, &x, 1e-6) > 1e-3);
    }
}

/// Two straight survey legs over a known seabed, as the sonar-SLAM baseline sees them: the map
/// run and, 0.3 m to starboard, the test run, both heading north at 1 m/s at 2 m depth, 1 Hz,
/// `n` samples. The seabed lies at depth 10 + 0.5 sin(x / 7) + 0.05 y, so each range is the
/// seabed depth under the vehicle minus its depth, plus N(0, σ²) noise with σ = `range_noise`.
/// Returns the pair (default settings) and the test run's noise-free ranges.
pub fn survey_navigation_pair(seed: u64, n: usize, range_noise: f64) -> (crate::format::NavigationPair, Vec<f64>) {
    use crate::baselines::sonar_slam::{Navigation, SonarSlamSettings};
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seabed = |x: f64, y: f64| 10.0 + 0.5 * (x / 7.0).sin() + 0.05 * y;
    let leg = |y0: f64, rng: &mut ChaCha8Rng| {
        let truth: Vec<f64> = (0..n).map(|k| seabed(k as f64, y0) - 2.0).collect();
        let ranges = truth.iter().map(|r| r + range_noise * rng.sample::<f64, _>(StandardNormal)).collect();
        let nav = Navigation {
            time: (0..n).map(|k| k as f64).collect(),
            body_velocity: Mat::from_fn(n, 3, |_, j| if j == 0 { 1.0 } else { 0.0 }),
            attitude: Mat::zeros(n, 3),
            depth: Some(vec![2.0; n]),
            ranges,
            initial_position: [0.0, y0, 2.0],
        };
        (nav, truth)
    };
    let (map, _) = leg(0.0, &mut rng);
    let (test, truth) = leg(0.3, &mut rng);
    (crate::format::NavigationPair { map, test, settings: SonarSlamSettings::default() }, truth)
}
