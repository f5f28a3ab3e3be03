//! Tests of `estimator::sysid`: known models recovered from their own data (noise-free and
//! noisy, seeded), the validation split, the simulation-error refinement, stability, errors.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use estimator::sysid::*;

const DT: f64 = 0.5;

/// The "true" grey-box velocity dynamics: damped, lightly coupled, 3 inputs
/// (surge, heave, yaw-rate-like commands).
fn true_blocks() -> (Mat<f64>, Mat<f64>) {
    let av = Mat::from_fn(3, 3, |i, j| {
        [[0.80, 0.05, 0.00], [-0.04, 0.75, 0.02], [0.00, 0.03, 0.70]][i][j]
    });
    let bv = Mat::from_fn(3, 3, |i, j| [[0.20, 0.00, 0.05], [0.01, 0.25, -0.04], [0.00, 0.02, 0.30]][i][j]);
    (av, bv)
}

fn grey(av: &Mat<f64>, bv: &Mat<f64>) -> (Mat<f64>, Mat<f64>) {
    let mut a = Mat::zeros(6, 6);
    let mut b = Mat::zeros(6, bv.ncols());
    for i in 0..3 {
        a[(i, i)] = 1.0;
        a[(i, 3 + i)] = DT;
        for j in 0..3 {
            a[(3 + i, 3 + j)] = av[(i, j)];
        }
        for j in 0..bv.ncols() {
            b[(3 + i, j)] = bv[(i, j)];
        }
    }
    (a, b)
}

/// A chirp-like, multi-level excitation (seeded): piecewise-constant random levels plus sines.
fn excitation(n: usize, seed: u64) -> Mat<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut u = Mat::zeros(n, 3);
    let mut level = [0.0; 3];
    for k in 0..n {
        if k % 8 == 0 {
            for l in level.iter_mut() {
                *l = rng.random_range(-1.0..1.0);
            }
        }
        for j in 0..3 {
            u[(k, j)] = level[j] + 0.3 * ((0.05 + 0.02 * j as f64) * (k * k) as f64 * 0.01).sin();
        }
    }
    u
}

/// States from the model, plus process noise `w_std` on the velocities and measurement noise
/// `v_std` on every state (seeded).
fn data(a: &Mat<f64>, b: &Mat<f64>, u: &Mat<f64>, w_std: f64, v_std: f64, seed: u64) -> IdData {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = u.nrows();
    let mut x = Mat::zeros(n, 6);
    for k in 0..n - 1 {
        for i in 0..6 {
            let mut s = 0.0;
            for j in 0..6 {
                s += a[(i, j)] * x[(k, j)];
            }
            for j in 0..u.ncols() {
                s += b[(i, j)] * u[(k, j)];
            }
            if i >= 3 {
                let e: f64 = rng.sample(StandardNormal);
                s += w_std * e;
            }
            x[(k + 1, i)] = s;
        }
    }
    let states = Mat::from_fn(n, 6, |k, j| {
        let e: f64 = rng.sample(StandardNormal);
        x[(k, j)] + v_std * e
    });
    IdData { states, inputs: u.clone(), dt: DT }
}

fn max_abs_diff(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    let mut m = 0.0f64;
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            m = m.max((a[(i, j)] - b[(i, j)]).abs());
        }
    }
    m
}

#[test]
fn grey_box_recovers_the_model_from_noise_free_data() {
    let (av, bv) = true_blocks();
    let (a, b) = grey(&av, &bv);
    let d = data(&a, &b, &excitation(400, 1), 0.0, 0.0, 2);
    let (id, val) = d.split(0.7).unwrap();
    let m = identify(&id, Some(&val), &IdOptions::default()).unwrap();
    assert_eq!(m.report.parameters, 18);
    assert!(max_abs_diff(&m.A, &a) < 1e-7, "A error {}", max_abs_diff(&m.A, &a));
    assert!(max_abs_diff(&m.B, &b) < 1e-7, "B error {}", max_abs_diff(&m.B, &b));
    assert!(m.C.is_none());
    for f in m.report.identification.fit_percent.iter().chain(m.report.validation.as_ref().unwrap().fit_percent.iter()) {
        assert!(*f > 99.99, "fit {f}");
    }
    assert!(m.report.stable);
    let rho = m.report.velocity_spectral_radius.unwrap();
    assert!(rho < 1.0 && rho > 0.5, "ρ(A_v) = {rho}");
    assert!((m.report.spectral_radius - 1.0).abs() < 1e-9, "the position integrators: ρ(A) = 1");
}

#[test]
fn grey_box_recovers_the_model_from_noisy_data_and_refinement_does_not_hurt() {
    let (av, bv) = true_blocks();
    let (a, b) = grey(&av, &bv);
    let d = data(&a, &b, &excitation(1200, 3), 0.01, 0.002, 4);
    let (id, val) = d.split(0.7).unwrap();
    let ls = identify(&id, Some(&val), &IdOptions { refine: false, ..IdOptions::default() }).unwrap();
    let m = identify(&id, Some(&val), &IdOptions::default()).unwrap();
    assert!(max_abs_diff(&m.A, &a) < 0.03, "A error {}", max_abs_diff(&m.A, &a));
    assert!(max_abs_diff(&m.B, &b) < 0.03, "B error {}", max_abs_diff(&m.B, &b));
    let r = m.report.refinement.as_ref().unwrap();
    assert!(r.cost_final <= r.cost_initial, "{} > {}", r.cost_final, r.cost_initial);
    assert!(r.iterations >= 1);
    // Velocities are fitted well in free run on data it has not seen.
    let v = m.report.validation.as_ref().unwrap();
    for j in 3..6 {
        assert!(v.fit_percent[j] > 85.0, "validation fit {:?}", v.fit_percent);
    }
    // The simulation-error fit of the refined model is at least that of least squares, on the
    // identification data (that is what it minimises; compare the summed squared RMSE scaled).
    let sse = |f: &FitReport| f.rmse.iter().map(|r| r * r).sum::<f64>();
    assert!(sse(&m.report.identification) <= sse(&ls.report.identification) * 1.05);
    assert_eq!(ls.report.refinement, None);
}

#[test]
fn black_box_has_72_parameters_and_recovers_a_model() {
    let (av, bv) = true_blocks();
    let (a, b) = grey(&av, &bv);
    let d = data(&a, &b, &excitation(300, 5), 0.0, 0.0, 6);
    let (id, val) = d.split(0.7).unwrap();
    let m = identify(&id, Some(&val), &IdOptions { structure: ModelStructure::BlackBox, ..IdOptions::default() }).unwrap();
    assert_eq!(m.report.parameters, 72);
    assert_eq!(ModelStructure::BlackBox.parameter_count(3), 72);
    assert_eq!(ModelStructure::GreyBox.parameter_count(3), 18);
    assert!(max_abs_diff(&m.A, &a) < 1e-5, "A error {}", max_abs_diff(&m.A, &a));
    assert!(max_abs_diff(&m.B, &b) < 1e-5, "B error {}", max_abs_diff(&m.B, &b));
    let c = m.C.as_ref().unwrap();
    let c_true = Mat::from_fn(3, 6, |i, j| if i == j { 1.0 } else { 0.0 });
    assert!(max_abs_diff(c, &c_true) < 1e-6, "C error {}", max_abs_diff(c, &c_true));
    for f in &m.report.validation.as_ref().unwrap().fit_percent {
        assert!(*f > 99.9, "fit {f}");
    }
}

#[test]
fn simulation_error_refinement_improves_a_poor_one_step_fit() {
    // Measurement noise on the states biases one-step least squares (errors in variables);
    // the free-run simulation fit must not be worse after refinement, and is usually better.
    let (av, bv) = true_blocks();
    let (a, b) = grey(&av, &bv);
    let d = data(&a, &b, &excitation(600, 7), 0.0, 0.05, 8);
    let m = identify(&d, None, &IdOptions::default()).unwrap();
    let r = m.report.refinement.unwrap();
    assert!(r.cost_final < r.cost_initial, "refinement must lower the simulation error: {} vs {}", r.cost_final, r.cost_initial);
    let av_hat = Mat::from_fn(3, 3, |i, j| m.A[(3 + i, 3 + j)]);
    assert!(max_abs_diff(&av_hat, &av) < 0.05, "A_v error {}", max_abs_diff(&av_hat, &av));
}

#[test]
fn fit_report_matches_the_formula() {
    let y = Mat::from_fn(4, 1, |k, _| [1.0, 2.0, 3.0, 4.0][k]);
    let yh = Mat::from_fn(4, 1, |k, _| [1.5, 2.0, 3.0, 3.5][k]);
    let f = fit_report(&y, &yh, &["a"]);
    // ‖y − ŷ‖ = √0.5, ‖y − ȳ‖ = √5.
    assert!((f.fit_percent[0] - 100.0 * (1.0 - (0.5f64 / 5.0).sqrt())).abs() < 1e-12);
    assert!((f.rmse[0] - (0.5f64 / 4.0).sqrt()).abs() < 1e-12);
    assert_eq!(f.samples, 4);
}

#[test]
fn spectral_radius_of_known_matrices() {
    let d = Mat::from_fn(2, 2, |i, j| if i == j { [0.5, -0.9][i] } else { 0.0 });
    assert!((spectral_radius(&d) - 0.9).abs() < 1e-12);
    // 0.8 × a rotation: complex pair of modulus 0.8.
    let (c, s) = (0.8 * 0.3f64.cos(), 0.8 * 0.3f64.sin());
    let r = Mat::from_fn(2, 2, |i, j| [[c, -s], [s, c]][i][j]);
    assert!((spectral_radius(&r) - 0.8).abs() < 1e-12);
}

#[test]
fn unstable_identified_velocity_dynamics_are_reported() {
    let av = Mat::from_fn(3, 3, |i, j| if i == j { 1.02 } else { 0.0 });
    let (_, bv) = true_blocks();
    let (a, b) = grey(&av, &bv);
    let d = data(&a, &b, &excitation(80, 9), 0.0, 0.0, 10);
    let m = identify(&d, None, &IdOptions::default()).unwrap();
    assert!(!m.report.stable);
    assert!((m.report.velocity_spectral_radius.unwrap() - 1.02).abs() < 1e-6);
}

#[test]
fn bad_data_gives_typed_errors() {
    let u = excitation(50, 11);
    let good = IdData { states: Mat::zeros(50, 6), inputs: u.clone(), dt: DT };
    let bad = IdData { states: Mat::zeros(50, 5), ..good.clone() };
    let e = identify(&bad, None, &IdOptions::default()).unwrap_err();
    assert_eq!(e.field(), "data.states");
    assert!(matches!(e, SysIdError::Shape { .. }));
    let bad = IdData { inputs: Mat::zeros(49, 3), ..good.clone() };
    assert_eq!(identify(&bad, None, &IdOptions::default()).unwrap_err().field(), "data.inputs");
    let mut bad = good.clone();
    bad.inputs[(7, 2)] = f64::NAN;
    assert_eq!(identify(&bad, None, &IdOptions::default()).unwrap_err().field(), "data.inputs[7][2]");
    let bad = IdData { dt: -1.0, ..good.clone() };
    assert_eq!(identify(&bad, None, &IdOptions::default()).unwrap_err().field(), "data.dt");
    let short = IdData { states: Mat::zeros(5, 6), inputs: Mat::zeros(5, 3), dt: DT };
    assert!(matches!(identify(&short, None, &IdOptions::default()).unwrap_err(), SysIdError::TooFewSamples { .. }));
    let val = IdData { states: Mat::zeros(20, 6), inputs: Mat::zeros(20, 2), dt: DT };
    assert_eq!(identify(&good, Some(&val), &IdOptions::default()).unwrap_err().field(), "validation.inputs");
    assert_eq!(good.split(1.5).unwrap_err().field(), "validation_fraction");
}

#[test]
fn missing_states_are_left_out_not_filled() {
    let (av, bv) = true_blocks();
    let (a, b) = grey(&av, &bv);
    let mut d = data(&a, &b, &excitation(300, 12), 0.0, 0.0, 13);
    for k in [10, 11, 50, 120] {
        d.states[(k, 4)] = f64::NAN;
    }
    let m = identify(&d, None, &IdOptions::default()).unwrap();
    assert!(max_abs_diff(&m.A, &a) < 1e-7 && max_abs_diff(&m.B, &b) < 1e-7);
}
