//! The baselines on long horizons: the dual Kalman smoother (n_T = 10 000) and the sonar-SLAM
//! baseline (map and test runs of 100 000 samples, k = 4, Butterworth pre-filter on).
//!
//! `cargo bench -p sdpgd-estimator --bench baselines`

use criterion::{Criterion, criterion_group, criterion_main};
use estimator::Control;
use estimator::baselines::sonar_slam::{Navigation, SonarSlamSettings, dead_reckoning, sonar_slam};
use estimator::smoother::dual_kalman_smoother;
use estimator::testing::{CovarianceKind, PriorKind, RandomProblemSpec, random_problem};
use faer::Mat;

fn curved_run(n: usize) -> Navigation {
    let yaw = |k: usize| 0.3 * (k as f64 / 40.0).sin() + 0.002 * k as f64;
    let mut run = Navigation {
        time: (0..n).map(|k| k as f64).collect(),
        body_velocity: Mat::from_fn(n, 3, |k, j| [1.0 + 0.2 * (k as f64 / 25.0).cos(), 0.05, 0.0][j]),
        attitude: Mat::from_fn(n, 3, |k, j| [0.01, 0.02, yaw(k)][j]),
        depth: None,
        ranges: vec![0.0; n],
        initial_position: [0.0, 0.0, 5.0],
    };
    let dr = dead_reckoning(&run).unwrap();
    run.depth = Some((0..n).map(|k| dr[(k, 2)]).collect());
    run.ranges = (0..n).map(|k| 20.0 + (dr[(k, 0)] / 10.0).sin() + (dr[(k, 1)] / 7.0).cos()).collect();
    run
}

fn baselines(c: &mut Criterion) {
    let mut g = c.benchmark_group("baselines");
    g.sample_size(10);
    for (name, covariance, n_y, bias) in [
        ("smoother_nT10000_independent_ny1", CovarianceKind::Independent, 1, false),
        ("smoother_nT10000_propagated_ny3_bias", CovarianceKind::Propagated, 3, true),
    ] {
        let spec = RandomProblemSpec { n_t: 10_000, n_x: 3, n_y, covariance, prior: PriorKind::RandomWalk, bias, missing_fraction: 0.1 };
        let p = random_problem(1, spec);
        g.bench_function(name, |b| b.iter(|| dual_kalman_smoother(&p, &Control::none()).unwrap()));
    }
    let run = curved_run(100_000);
    let settings = SonarSlamSettings { neighbours: 4, prefilter: true, prefilter_cutoff_hz: 0.1, ..Default::default() };
    g.bench_function("sonar_slam_100000_k4_prefilter", |b| b.iter(|| sonar_slam(&run, &run, &settings).unwrap()));
    g.finish();
}

criterion_group!(benches, baselines);
criterion_main!(benches);
