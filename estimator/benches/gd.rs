//! GD stage alone (warm start at the prior mean, and at the dual Kalman smoother's estimate;
//! `GdMethod::Auto`, i.e. Newton / trust region)
//! and one cost + gradient evaluation, on the depth-like independent-model problem
//! (n_x = 6, n_y = 1, random-walk prior) at n_T = 100 … 100 000.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use estimator::cost::CostModel;
use estimator::gd::minimize;
use estimator::testing::depth_like_problem;
use estimator::{Control, GdSettings};

const SIZES: [usize; 4] = [100, 1_000, 10_000, 100_000];

fn bench(c: &mut Criterion) {
    let mut gd = c.benchmark_group("gd");
    gd.sample_size(10);
    for &n_t in &SIZES {
        let p = depth_like_problem(1, n_t);
        let mut z0 = p.prior.mean_vector();
        z0.resize(p.n_decision(), 0.0);
        let settings = GdSettings::default();
        let out = minimize(&p, z0.clone(), &settings, &Control::none()).unwrap();
        eprintln!(
            "n_T = {n_t}: {} ({} iterations, {:?}), J {:.6e} -> {:.6e}, |g|_inf {:.2e}",
            out.method, out.iterations, out.stop_reason, out.cost_start, out.cost, out.gradient_norm
        );
        gd.bench_with_input(BenchmarkId::from_parameter(n_t), &n_t, |b, _| {
            b.iter(|| minimize(&p, z0.clone(), &settings, &Control::none()).unwrap())
        });
    }
    gd.finish();
    // The same problems from the dual Kalman smoother's warm start (O(n_T), closed form): how
    // the service starts GD on long horizons. The warm start itself is not timed here.
    let mut gs = c.benchmark_group("gd_from_smoother");
    gs.sample_size(10);
    for &n_t in &SIZES {
        let p = depth_like_problem(1, n_t);
        let z0 = estimator::smoother::dual_kalman_smoother(&p, &Control::none()).unwrap();
        let settings = GdSettings::default();
        let out = minimize(&p, z0.clone(), &settings, &Control::none()).unwrap();
        eprintln!(
            "n_T = {n_t} from the smoother: {} ({} iterations, {:?}), J {:.6e} -> {:.6e}",
            out.method, out.iterations, out.stop_reason, out.cost_start, out.cost
        );
        gs.bench_with_input(BenchmarkId::from_parameter(n_t), &n_t, |b, _| {
            b.iter(|| minimize(&p, z0.clone(), &settings, &Control::none()).unwrap())
        });
    }
    gs.finish();
    let mut cg = c.benchmark_group("cost_grad");
    for &n_t in &SIZES {
        let p = depth_like_problem(1, n_t);
        let model = CostModel::new(&p).unwrap();
        let z0 = p.prior.mean_vector();
        let mut g = vec![0.0; z0.len()];
        if n_t >= 10_000 {
            cg.sample_size(20);
        }
        cg.bench_with_input(BenchmarkId::from_parameter(n_t), &n_t, |b, _| b.iter(|| model.cost_grad(&z0, &mut g).unwrap()));
    }
    cg.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
