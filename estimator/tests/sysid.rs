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
    IdData { states, inputs: u.clone(), dt: DT, attitude: None }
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
fn unstable_velocity_dynamics_are_reported_when_stability_is_not_enforced() {
    let av = Mat::from_fn(3, 3, |i, j| if i == j { 1.02 } else { 0.0 });
    let (_, bv) = true_blocks();
    let (a, b) = grey(&av, &bv);
    let d = data(&a, &b, &excitation(80, 9), 0.0, 0.0, 10);
    let m = identify(&d, None, &IdOptions { enforce_stability: false, ..IdOptions::default() }).unwrap();
    assert!(!m.report.stable);
    assert!(!m.report.stability_enforced);
    assert_eq!(m.report.start, ModelStart::LeastSquares);
    assert!((m.report.velocity_spectral_radius.unwrap() - 1.02).abs() < 1e-6);
}

#[test]
fn enforced_stability_keeps_both_structures_stable_on_unstable_data() {
    // The data come from growing velocity dynamics (ρ(A_v) = 1.02): least squares recovers
    // them exactly, so only the constraint can make the result stable.
    let av = Mat::from_fn(3, 3, |i, j| if i == j { 1.02 } else { 0.0 });
    let (_, bv) = true_blocks();
    let (a, b) = grey(&av, &bv);
    let d = data(&a, &b, &excitation(80, 9), 0.0, 0.0, 10);
    let g = identify(&d, None, &IdOptions::default()).unwrap();
    assert!(g.report.stable && g.report.stability_enforced);
    assert!(matches!(g.report.start, ModelStart::LeastSquaresStabilised | ModelStart::StaticGain), "{:?}", g.report.start);
    assert!(g.report.velocity_spectral_radius.unwrap() < 1.0);
    let av_hat = Mat::from_fn(3, 3, |i, j| g.A[(3 + i, 3 + j)]);
    assert!(spectral_radius(&av_hat) < 1.0);
    // The refinement still lowered the simulation error from the scaled start.
    let r = g.report.refinement.as_ref().unwrap();
    assert!(r.cost_final < r.cost_initial, "{} vs {}", r.cost_final, r.cost_initial);
    let bb = identify(&d, None, &IdOptions { structure: ModelStructure::BlackBox, ..IdOptions::default() }).unwrap();
    assert!(bb.report.stable, "black box rho {}", bb.report.spectral_radius);
    assert!(spectral_radius(&bb.A) <= 1.0 + MARGINAL_TOLERANCE);
    assert_eq!(bb.report.start, ModelStart::GreyBox, "the black box's least squares is unstable here");
}

/// R = R_z(ψ) R_y(θ) R_x(φ), body to world (ZYX), written out here independently of the crate.
fn body_to_world(roll: f64, pitch: f64, yaw: f64) -> [[f64; 3]; 3] {
    let rx = [[1.0, 0.0, 0.0], [0.0, roll.cos(), -roll.sin()], [0.0, roll.sin(), roll.cos()]];
    let ry = [[pitch.cos(), 0.0, pitch.sin()], [0.0, 1.0, 0.0], [-pitch.sin(), 0.0, pitch.cos()]];
    let rz = [[yaw.cos(), -yaw.sin(), 0.0], [yaw.sin(), yaw.cos(), 0.0], [0.0, 0.0, 1.0]];
    let mul = |a: [[f64; 3]; 3], b: [[f64; 3]; 3]| -> [[f64; 3]; 3] { std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum())) };
    mul(rz, mul(ry, rx))
}

/// A vehicle whose velocity dynamics are linear in its own frame, turning and pitching:
/// ν_{k+1} = A_v ν_k + B_v u_k, ψ_{k+1} = ψ_k + dt·0.4·u_k[2] (the third input is a yaw-rate
/// command), θ_k = 0.25 sin(0.05 k), φ_k = 0.05 sin(0.13 k), p_{k+1} = p_k + dt R_k ν_k;
/// returns the world states [p, R_k ν_k] and the attitudes.
fn turning_data(av: &Mat<f64>, bv: &Mat<f64>, u: &Mat<f64>) -> IdData {
    let n = u.nrows();
    let (mut p, mut nu, mut psi) = ([0.0f64; 3], [0.5f64, 0.0, 0.0], 0.3f64);
    let mut states = Mat::zeros(n, 6);
    let mut attitude = Vec::with_capacity(n);
    for k in 0..n {
        let (roll, pitch) = (0.05 * (0.13 * k as f64).sin(), 0.25 * (0.05 * k as f64).sin());
        let r = body_to_world(roll, pitch, psi);
        let v: [f64; 3] = std::array::from_fn(|i| (0..3).map(|j| r[i][j] * nu[j]).sum());
        for j in 0..3 {
            states[(k, j)] = p[j];
            states[(k, 3 + j)] = v[j];
        }
        attitude.push([roll, pitch, psi]);
        for j in 0..3 {
            p[j] += DT * v[j];
        }
        let mut next = [0.0; 3];
        for i in 0..3 {
            next[i] = (0..3).map(|j| av[(i, j)] * nu[j] + bv[(i, j)] * u[(k, j)]).sum();
        }
        nu = next;
        psi += DT * 0.4 * u[(k, 2)];
    }
    IdData { states, inputs: u.clone(), dt: DT, attitude: Some(attitude) }
}

#[test]
fn body_frame_identifies_a_turning_pitching_vehicle_that_the_world_frame_cannot() {
    let (av, bv) = true_blocks();
    let d = turning_data(&av, &bv, &excitation(500, 21));
    let yaw: Vec<f64> = d.attitude.as_ref().unwrap().iter().map(|a| a[2]).collect();
    let turn = yaw.iter().cloned().fold(f64::NEG_INFINITY, f64::max) - yaw.iter().cloned().fold(f64::INFINITY, f64::min);
    assert!(turn > 2.0, "the run turns by {turn} rad");
    let (id, val) = d.split(0.6).unwrap();
    let m = identify(&id, Some(&val), &IdOptions::default()).unwrap();
    assert_eq!(m.velocity_frame, VelocityFrame::Body);
    assert_eq!(m.report.velocity_frame, VelocityFrame::Body);
    let av_hat = Mat::from_fn(3, 3, |i, j| m.A[(3 + i, 3 + j)]);
    let bv_hat = Mat::from_fn(3, 3, |i, j| m.B[(3 + i, j)]);
    assert!(max_abs_diff(&av_hat, &av) < 1e-7 && max_abs_diff(&bv_hat, &bv) < 1e-7, "A_v {:?}", av_hat);
    let v = m.report.validation.as_ref().unwrap();
    assert!(v.rmse.iter().all(|r| *r < 1e-6), "validation RMSE {:?}", v.rmse);
    // The model, simulated in its frame from the first state, reproduces the data (checks
    // simulate_in_frame against the independent generator above).
    let x0: Vec<f64> = (0..6).map(|j| d.states[(0, j)]).collect();
    let sim = simulate_in_frame(&m.A, &m.B, &x0, &d.inputs, d.attitude.as_deref());
    assert!(max_abs_diff(&sim, &d.states) < 1e-6, "free run off by {}", max_abs_diff(&sim, &d.states));
    // The same data without the attitude: world-frame velocities, a linear model cannot follow
    // the turns.
    let strip = |x: &IdData| IdData { attitude: None, ..x.clone() };
    let w = identify(&strip(&id), Some(&strip(&val)), &IdOptions::default()).unwrap();
    assert_eq!(w.velocity_frame, VelocityFrame::World);
    let wv = w.report.validation.as_ref().unwrap();
    for j in 0..3 {
        assert!(wv.rmse[j] > 1e3 * v.rmse[j].max(1e-9), "world frame position RMSE {:?} vs body {:?}", wv.rmse, v.rmse);
    }
    // The black box in the body frame fits it too.
    let bb = identify(&id, Some(&val), &IdOptions { structure: ModelStructure::BlackBox, ..IdOptions::default() }).unwrap();
    assert!(bb.report.stable);
    for f in &bb.report.validation.as_ref().unwrap().fit_percent {
        assert!(*f > 99.0, "black box validation fit {:?}", bb.report.validation);
    }
}

/// A velocity loop that settles within one sample: v_k = u(t_k + 0.1 s) (smooth chirps), positions
/// integrate. The one-step regression of v_{k+1} on (v_k, u_k) extrapolates (v_{k+1} ≈ 2u_k −
/// v_k, unstable); the static-gain start and the constrained refinement give a stable model
/// whose free run follows the positions.
#[test]
fn a_loop_faster_than_the_sample_time_gets_a_stable_model_that_simulates() {
    let n = 400;
    let cmd = |t: f64, j: usize| 0.5 * (0.02 * (1.0 + j as f64) * t + 0.0015 * t * t).sin() + if j == 0 { 0.6 } else { 0.0 };
    let u = Mat::from_fn(n, 3, |k, j| cmd(k as f64 * DT, j));
    let mut states = Mat::zeros(n, 6);
    for k in 0..n {
        for j in 0..3 {
            // The velocity is the command a little ahead (what the command does over the
            // coming interval shows at the sample already).
            states[(k, 3 + j)] = cmd(k as f64 * DT + 0.1, j);
            if k > 0 {
                states[(k, j)] = states[(k - 1, j)] + DT * states[(k - 1, 3 + j)];
            }
        }
    }
    let d = IdData { states, inputs: u, dt: DT, attitude: None };
    let (id, val) = d.split(0.6).unwrap();
    let free = identify(&id, Some(&val), &IdOptions { enforce_stability: false, refine: false, ..IdOptions::default() }).unwrap();
    assert!(free.report.velocity_spectral_radius.unwrap() > 1.0, "least squares extrapolates: rho {}", free.report.velocity_spectral_radius.unwrap());
    let m = identify(&id, Some(&val), &IdOptions::default()).unwrap();
    assert!(m.report.stable);
    let v = m.report.validation.as_ref().unwrap();
    for j in 0..3 {
        assert!(v.fit_percent[j] > 70.0, "validation position fit {:?}", v.fit_percent);
        assert!(v.fit_percent[j] > free.report.validation.as_ref().unwrap().fit_percent[j]);
    }
}

#[test]
fn simulate_in_frame_without_attitude_or_level_and_north_is_the_world_model() {
    let (av, bv) = true_blocks();
    let (a, b) = grey(&av, &bv);
    let u = excitation(60, 22);
    let x0 = [1.0, -2.0, 5.0, 0.3, 0.1, 0.0];
    let world = simulate(&a, &b, &x0, &u);
    assert_eq!(simulate_in_frame(&a, &b, &x0, &u, None), world);
    let zero = simulate_in_frame(&a, &b, &x0, &u, Some(&vec![[0.0; 3]; 60]));
    assert!(max_abs_diff(&zero, &world) < 1e-12);
}

#[test]
fn attitude_errors_name_the_field() {
    let (av, bv) = true_blocks();
    let d = turning_data(&av, &bv, &excitation(60, 23));
    let short = IdData { attitude: Some(vec![[0.0; 3]; 10]), ..d.clone() };
    let e = identify(&short, None, &IdOptions::default()).unwrap_err();
    assert_eq!(e.field(), "data.attitude");
    let mut nan = d.clone();
    nan.attitude.as_mut().unwrap()[7][1] = f64::NAN;
    assert_eq!(identify(&nan, None, &IdOptions::default()).unwrap_err().field(), "data.attitude[7]");
    let world_val = IdData { attitude: None, ..d.clone() };
    assert_eq!(identify(&d, Some(&world_val), &IdOptions::default()).unwrap_err().field(), "validation.attitude");
}

#[test]
fn bad_data_gives_typed_errors() {
    let u = excitation(50, 11);
    let good = IdData { states: Mat::zeros(50, 6), inputs: u.clone(), dt: DT, attitude: None };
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
    let short = IdData { states: Mat::zeros(5, 6), inputs: Mat::zeros(5, 3), dt: DT, attitude: None };
    assert!(matches!(identify(&short, None, &IdOptions::default()).unwrap_err(), SysIdError::TooFewSamples { .. }));
    let val = IdData { states: Mat::zeros(20, 6), inputs: Mat::zeros(20, 2), dt: DT, attitude: None };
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
