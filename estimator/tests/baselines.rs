//! The thesis' baselines: the zero-phase Butterworth low-pass and the sonar-SLAM baseline
//! (dead reckoning, Kalman filter, k-nearest-neighbour map lookup), plus the metrics they are
//! scored with. Fixed seeds throughout.
#![allow(non_snake_case)]

use std::f64::consts::PI;

use estimator::baselines::BaselineError;
use estimator::baselines::filter::{LowPassFilter, filtfilt_gain, lowpass_filtfilt};
use estimator::baselines::sonar_slam::{
    KalmanSettings, Navigation, SonarMap, SonarSlamSettings, body_to_world, dead_reckoning, kalman_track, sonar_slam,
};
use estimator::metrics::{Scores, r_squared, rmse, scores};
use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, StandardNormal};

// ---------------------------------------------------------------------------------------------
// Filter
// ---------------------------------------------------------------------------------------------

/// Least-squares fit x ≈ a sin(ωt) + b cos(ωt) over `range`: amplitude and phase (rad) relative
/// to sin(ωt).
fn fit_sinusoid(x: &[f64], omega: f64, fs: f64, range: std::ops::Range<usize>) -> (f64, f64) {
    let (mut ss, mut cc, mut sc, mut xs, mut xc) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for k in range {
        let t = k as f64 / fs;
        let (s, c) = (omega * t).sin_cos();
        ss += s * s;
        cc += c * c;
        sc += s * c;
        xs += x[k] * s;
        xc += x[k] * c;
    }
    let det = ss * cc - sc * sc;
    let a = (xs * cc - xc * sc) / det;
    let b = (xc * ss - xs * sc) / det;
    ((a * a + b * b).sqrt(), b.atan2(a))
}

fn sinusoid(n: usize, f: f64, fs: f64, amp: f64) -> Vec<f64> {
    (0..n).map(|k| amp * (2.0 * PI * f * k as f64 / fs).sin()).collect()
}

#[test]
fn passband_sinusoid_passes_with_zero_phase() {
    let (fs, fc, f, amp) = (100.0, 10.0, 1.0, 2.0);
    let n = 3000;
    let x = sinusoid(n, f, fs, amp);
    let y = lowpass_filtfilt(&x, fs, fc).unwrap();
    let interior = 200..n - 200;
    let max_err = interior.clone().map(|k| (y[k] - x[k]).abs()).fold(0.0, f64::max);
    assert!(max_err < 0.01 * amp, "pass-band error {max_err} ≥ 1% of the amplitude");
    let (a, phase) = fit_sinusoid(&y, 2.0 * PI * f, fs, interior.clone());
    assert!((a / amp - 1.0).abs() < 0.01, "amplitude ratio {}", a / amp);
    assert!(phase.abs() < 1e-4, "phase {phase} rad: not zero-phase");

    // The same filter run forwards only lags: the zero-phase check above would catch it.
    let forward = butterworth::Filter::new(4, fs, butterworth::Cutoff::LowPass(fc)).unwrap().forward(&x);
    let (_, lag) = fit_sinusoid(&forward, 2.0 * PI * f, fs, interior);
    assert!(lag < -0.05, "forward-only phase {lag} should be a clear lag");
}

#[test]
fn stopband_attenuation_is_that_of_a_fourth_order_filtfilt() {
    let (fs, fc) = (100.0, 10.0);
    let n = 4000;
    let filter = LowPassFilter::new(fs, fc).unwrap();
    for f in [fc, 1.5 * fc, 2.0 * fc, 2.5 * fc] {
        let x = sinusoid(n, f, fs, 1.0);
        let y = filter.filtfilt(&x);
        let (a, phase) = fit_sinusoid(&y, 2.0 * PI * f, fs, 400..n - 400);
        let g = filtfilt_gain(f, fs, fc);
        assert!((a / g - 1.0).abs() < 0.02, "f = {f}: gain {a:e}, theory {g:e}");
        assert!(phase.abs() < 1e-3 || a < 1e-6, "f = {f}: phase {phase}");
        // A 4th-order filtfilt falls as Ω^-8; a 2nd-order one (Ω^-4) would be far above it.
        if f >= 2.0 * fc {
            let omega = (PI * f / fs).tan() / (PI * fc / fs).tan();
            let second_order = 1.0 / (1.0 + omega.powi(4));
            assert!(a < 0.1 * second_order, "f = {f}: {a:e} not below a 2nd-order response {second_order:e}");
        }
    }
    // −6 dB at the cutoff.
    assert!((filtfilt_gain(fc, fs, fc) - 0.5).abs() < 1e-12);
}

#[test]
fn filter_gaps_and_settings() {
    let mut x = sinusoid(500, 0.5, 50.0, 1.0);
    for v in &mut x[200..210] {
        *v = f64::NAN;
    }
    let y = lowpass_filtfilt(&x, 50.0, 5.0).unwrap();
    for (k, v) in y.iter().enumerate() {
        assert_eq!(v.is_nan(), (200..210).contains(&k), "sample {k}");
    }
    for k in (20..180).chain(230..480) {
        assert!((y[k] - x[k]).abs() < 0.01, "sample {k}: {} vs {}", y[k], x[k]);
    }
    let e = lowpass_filtfilt(&x, 50.0, 25.0).unwrap_err();
    assert_eq!(e.field(), "cutoff_hz");
    assert!(matches!(e, BaselineError::Setting { .. }));
    assert_eq!(lowpass_filtfilt(&x, -1.0, 5.0).unwrap_err().field(), "sample_rate_hz");
}

// ---------------------------------------------------------------------------------------------
// Sonar SLAM
// ---------------------------------------------------------------------------------------------

fn nav(
    time: Vec<f64>,
    vel: impl Fn(usize) -> [f64; 3],
    att: impl Fn(usize) -> [f64; 3],
    depth: Option<Vec<f64>>,
    ranges: Vec<f64>,
    p0: [f64; 3],
) -> Navigation {
    let n = time.len();
    Navigation {
        body_velocity: Mat::from_fn(n, 3, |k, j| vel(k)[j]),
        attitude: Mat::from_fn(n, 3, |k, j| att(k)[j]),
        time,
        depth,
        ranges,
        initial_position: p0,
    }
}

fn uneven_time(n: usize) -> Vec<f64> {
    (0..n).map(|k| 0.5 * k as f64 + 0.1 * (k as f64).sin()).collect()
}

#[test]
fn dead_reckoning_of_constant_body_velocity_is_the_analytic_line() {
    let n = 100;
    let t = uneven_time(n);
    let p0 = [10.0, -5.0, 3.0];
    let u = 1.5;
    // Forward velocity, yaw 0.7, roll 0.3 (roll cannot matter for a forward velocity), pitch 0.
    let yaw: f64 = 0.7;
    let mut run = nav(t.clone(), |_| [u, 0.0, 0.0], |_| [0.3, 0.0, yaw], None, vec![0.0; n], p0);
    // A dropout holds the last velocity: the line is unchanged.
    run.body_velocity[(40, 1)] = f64::NAN;
    let p = dead_reckoning(&run).unwrap();
    for k in 0..n {
        let s = (t[k] - t[0]) * u;
        let want = [p0[0] + s * yaw.cos(), p0[1] + s * yaw.sin(), p0[2]];
        for j in 0..3 {
            assert!((p[(k, j)] - want[j]).abs() < 1e-12 * (1.0 + s), "k={k} axis {j}: {} vs {}", p[(k, j)], want[j]);
        }
    }
    // Nose up by 0.2 rad: the vehicle climbs (NED z decreases) at u·sin 0.2.
    let pitch: f64 = 0.2;
    let run = nav(t.clone(), |_| [u, 0.0, 0.0], |_| [0.0, pitch, yaw], None, vec![0.0; n], p0);
    let p = dead_reckoning(&run).unwrap();
    let s = (t[n - 1] - t[0]) * u;
    let want = [p0[0] + s * pitch.cos() * yaw.cos(), p0[1] + s * pitch.cos() * yaw.sin(), p0[2] - s * pitch.sin()];
    for j in 0..3 {
        assert!((p[(n - 1, j)] - want[j]).abs() < 1e-11, "axis {j}");
    }
    // Facing east (yaw π/2), a velocity to starboard (FRD y) moves south (−x).
    let r = body_to_world(0.0, 0.0, PI / 2.0);
    assert!((r[0][1] + 1.0).abs() < 1e-15 && r[1][1].abs() < 1e-15);
    // Rolled right (starboard down) by φ, the body-down axis tilts to port: world y = −sin φ,
    // z = cos φ.
    let phi: f64 = 0.4;
    let r = body_to_world(phi, 0.0, 0.0);
    assert!((r[1][2] + phi.sin()).abs() < 1e-15 && (r[2][2] - phi.cos()).abs() < 1e-15);
}

/// A curved track with a smooth seabed: the map run and the test run are the same noise-free run.
fn curved_run(n: usize) -> Navigation {
    let t: Vec<f64> = (0..n).map(|k| k as f64).collect();
    let yaw = |k: usize| 0.3 * (k as f64 / 40.0).sin() + 0.002 * k as f64;
    let mut run = nav(
        t,
        |k| [1.0 + 0.2 * (k as f64 / 25.0).cos(), 0.05, 0.0],
        move |k| [0.01, 0.02, yaw(k)],
        Some(vec![0.0; n]),
        vec![0.0; n],
        [0.0, 0.0, 5.0],
    );
    let dr = dead_reckoning(&run).unwrap();
    run.depth = Some((0..n).map(|k| dr[(k, 2)]).collect());
    run.ranges = (0..n).map(|k| 20.0 + (dr[(k, 0)] / 10.0).sin() + (dr[(k, 1)] / 7.0).cos()).collect();
    run
}

#[test]
fn identical_noise_free_map_run_reproduces_the_ranges_exactly() {
    let run = curved_run(300);
    for neighbours in [1, 4] {
        let settings = SonarSlamSettings { neighbours, ..Default::default() };
        let out = sonar_slam(&run, &run, &settings).unwrap();
        assert!(!out.filtered_map);
        assert_eq!(out.ranges.len(), run.len());
        for k in 0..run.len() {
            assert_eq!(out.ranges[k], run.ranges[k], "k={neighbours}: sample {k}");
        }
        assert_eq!(out.positions.nrows(), run.len());
    }
}

/// Simulate one run from the Kalman filter's own model: constant velocity driven by white
/// acceleration (sampled exactly), DVL noise, depth noise, random attitude.
struct Sim {
    run: Navigation,
    truth: Mat<f64>,
    velocity: Mat<f64>,
}

fn simulate(rng: &mut ChaCha8Rng, n: usize, dt: f64, ks: &KalmanSettings) -> Sim {
    let q = ks.acceleration_noise.powi(2);
    // Cholesky factor of q [[dt³/3, dt²/2], [dt²/2, dt]].
    let l11 = (q * dt.powi(3) / 3.0).sqrt();
    let l21 = q * dt * dt / 2.0 / l11;
    let l22 = (q * dt - l21 * l21).sqrt();
    let nrm = |rng: &mut ChaCha8Rng| -> f64 { StandardNormal.sample(rng) };
    let mut pos = [0.0, 0.0, 10.0];
    let mut vel = [0.0; 3];
    for v in &mut vel {
        *v = ks.initial_velocity_std * nrm(rng);
    }
    let mut truth = Mat::zeros(n, 3);
    let mut velocity = Mat::zeros(n, 3);
    let mut body = Mat::zeros(n, 3);
    let mut att = Mat::zeros(n, 3);
    let mut depth = vec![0.0; n];
    let mut yaw = 0.0;
    for k in 0..n {
        if k > 0 {
            for j in 0..3 {
                let (e1, e2) = (nrm(rng), nrm(rng));
                pos[j] += vel[j] * dt + l11 * e1;
                vel[j] += l21 * e1 + l22 * e2;
            }
        }
        yaw += 0.05 * nrm(rng);
        let (roll, pitch) = (0.05 * nrm(rng), 0.05 * nrm(rng));
        let r = body_to_world(roll, pitch, yaw);
        // v_b = Rᵀ v_w + noise (isotropic, so the same as world-frame noise).
        for i in 0..3 {
            let mut s = 0.0;
            for j in 0..3 {
                s += r[j][i] * vel[j];
            }
            body[(k, i)] = s + ks.dvl_noise_std * nrm(rng);
        }
        att[(k, 0)] = roll;
        att[(k, 1)] = pitch;
        att[(k, 2)] = yaw;
        depth[k] = pos[2] + ks.depth_noise_std * nrm(rng);
        for j in 0..3 {
            truth[(k, j)] = pos[j];
            velocity[(k, j)] = vel[j];
        }
    }
    let run = Navigation {
        time: (0..n).map(|k| k as f64 * dt).collect(),
        body_velocity: body,
        attitude: att,
        depth: Some(depth),
        ranges: vec![f64::NAN; n],
        initial_position: [0.0, 0.0, 10.0],
    };
    Sim { run, truth, velocity }
}

/// With data drawn from its own model, the Kalman filter must (i) be consistent: on every axis
/// its reported position variance matches the actual squared error (normalised estimation error
/// squared ≈ 1 per axis, which checks the process-noise growth horizontally and the depth update
/// vertically); (ii) beat dead reckoning by far in depth, where it has a depth sensor, and not
/// lose to it horizontally (both integrate the same velocities there: the optimal causal estimate
/// can only tie or win); (iii) estimate the velocity much better than the raw DVL measures it.
#[test]
fn kalman_filter_is_consistent_and_beats_dead_reckoning() {
    let ks = KalmanSettings {
        acceleration_noise: 0.05,
        dvl_noise_std: 0.1,
        depth_noise_std: 0.2,
        initial_position_std: 0.0,
        initial_velocity_std: 0.5,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(2007);
    let (runs, n, dt) = (100, 200, 1.0);
    let mut mse_kf = [0.0; 3];
    let mut mse_dr = [0.0; 3];
    let (mut vel_kf, mut vel_dvl) = (0.0, 0.0);
    let mut nees = [0.0; 3];
    let mut nees_count = 0usize;
    for _ in 0..runs {
        let sim = simulate(&mut rng, n, dt, &ks);
        let track = kalman_track(&sim.run, &ks).unwrap();
        let dr = dead_reckoning(&sim.run).unwrap();
        for k in 0..n {
            for j in 0..3 {
                let e = track.positions[(k, j)] - sim.truth[(k, j)];
                mse_kf[j] += e * e;
                let d = dr[(k, j)] - sim.truth[(k, j)];
                mse_dr[j] += d * d;
                if k % 20 == 19 {
                    nees[j] += e * e / track.position_std[(k, j)].powi(2);
                }
            }
            if k % 20 == 19 {
                nees_count += 1;
            }
            let measured = sim.run.world_velocity(k).unwrap();
            for (j, m) in measured.iter().enumerate() {
                vel_kf += (track.velocities[(k, j)] - sim.velocity[(k, j)]).powi(2);
                vel_dvl += (m - sim.velocity[(k, j)]).powi(2);
            }
        }
    }
    // 1000 samples per axis (10 steps of each of 100 independent runs, correlated within a run)
    // of a χ²₁: mean 1; ±0.3 is over 3 standard errors even if each run counted only once.
    for (j, total) in nees.iter().enumerate() {
        let mean = total / nees_count as f64;
        assert!((mean - 1.0).abs() < 0.3, "axis {j}: mean NEES {mean}, expected ≈ 1");
    }
    assert!(mse_kf[2] < 0.05 * mse_dr[2], "depth axis: KF {} vs DR {}", mse_kf[2], mse_dr[2]);
    for j in 0..2 {
        assert!(mse_kf[j] < 1.02 * mse_dr[j], "axis {j}: KF MSE {} vs DR MSE {}", mse_kf[j], mse_dr[j]);
    }
    assert!(vel_kf < 0.6 * vel_dvl, "velocity MSE: KF {vel_kf} vs raw DVL {vel_dvl}");
}

/// A straight survey line with a noisy sonar on the map run: the pre-filter brings the
/// reconstruction of a parallel test line closer to the noise-free seabed.
#[test]
fn prefilter_reduces_rmse_against_the_noise_free_profile() {
    let n = 600;
    let profile = |x: f64| 20.0 + 2.0 * (2.0 * PI * x / 200.0).sin() + 0.5 * (2.0 * PI * x / 60.0).sin();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let noise = Normal::new(0.0, 0.2).unwrap();
    let t: Vec<f64> = (0..n).map(|k| k as f64).collect();
    let map_ranges: Vec<f64> = (0..n).map(|k| profile(k as f64) + noise.sample(&mut rng)).collect();
    let map_run = nav(t.clone(), |_| [1.0, 0.0, 0.0], |_| [0.0, 0.0, 0.0], None, map_ranges, [0.0, 0.0, 5.0]);
    // The test line runs 0.5 m to starboard, half a sample out of step.
    let test_run = nav(
        t.iter().map(|v| v + 0.5).collect(),
        |_| [1.0, 0.0, 0.0],
        |_| [0.0, 0.0, 0.0],
        None,
        vec![f64::NAN; n],
        [0.5, 0.5, 5.0],
    );
    let plain = SonarSlamSettings::default();
    let filtered = SonarSlamSettings { prefilter: true, prefilter_cutoff_hz: 0.05, ..Default::default() };
    let a = sonar_slam(&map_run, &test_run, &plain).unwrap();
    let b = sonar_slam(&map_run, &test_run, &filtered).unwrap();
    assert!(!a.filtered_map && b.filtered_map);
    let reference: Vec<f64> = (0..n).map(|k| profile(b.positions[(k, 0)])).collect();
    let (rmse_plain, rmse_filtered) = (rmse(&a.ranges, &reference).unwrap(), rmse(&b.ranges, &reference).unwrap());
    assert!(rmse_plain > 0.15, "unfiltered RMSE {rmse_plain} should reflect the 0.2 m noise");
    assert!(rmse_filtered < 0.5 * rmse_plain, "pre-filter RMSE {rmse_filtered} vs {rmse_plain}");
    let r2 = (r_squared(&a.ranges, &reference).unwrap(), r_squared(&b.ranges, &reference).unwrap());
    assert!(r2.1 > r2.0, "R² {r2:?}");
}

#[test]
fn map_lookup_weights_and_duplicates() {
    let map = SonarMap::from_points(&[[0.0, 0.0], [2.0, 0.0], [50.0, 50.0]], &[1.0, 3.0, 100.0], false).unwrap();
    assert_eq!(map.range_at(0.5, 0.0, 1), 1.0);
    // w = 1/0.5 and 1/1.5: (2·1 + (2/3)·3) / (8/3) = 1.5.
    assert!((map.range_at(0.5, 0.0, 2) - 1.5).abs() < 1e-14);
    // k larger than the map uses all points; an exact hit returns that point's range.
    assert_eq!(map.range_at(2.0, 0.0, 10), 3.0);

    // A stationary vehicle puts many samples at one position: merged (mean range), no panic.
    let n = 100;
    let still = nav(
        (0..n).map(|k| k as f64).collect(),
        |_| [0.0; 3],
        |_| [0.0; 3],
        None,
        (0..n).map(|k| k as f64).collect(),
        [1.0, 2.0, 3.0],
    );
    let map = SonarMap::build(&still, &SonarSlamSettings::default()).unwrap();
    assert_eq!(map.len(), 1);
    assert!((map.range_at(0.0, 0.0, 1) - 49.5).abs() < 1e-12);
    // Missing ranges are left out; a map without any range is an error naming the field.
    let empty = nav(vec![0.0, 1.0], |_| [1.0, 0.0, 0.0], |_| [0.0; 3], None, vec![f64::NAN; 2], [0.0; 3]);
    assert_eq!(SonarMap::build(&empty, &SonarSlamSettings::default()).unwrap_err().field(), "map.ranges");
}

#[test]
fn invalid_settings_and_inputs_are_typed_errors() {
    let run = curved_run(50);
    let cases: Vec<(SonarSlamSettings, &str)> = vec![
        (SonarSlamSettings { neighbours: 0, ..Default::default() }, "neighbours"),
        (
            SonarSlamSettings {
                kalman: KalmanSettings { dvl_noise_std: 0.0, ..Default::default() },
                ..Default::default()
            },
            "kalman.dvl_noise_std",
        ),
        (
            SonarSlamSettings {
                kalman: KalmanSettings { acceleration_noise: f64::NAN, ..Default::default() },
                ..Default::default()
            },
            "kalman.acceleration_noise",
        ),
        // Derived sample rate 1 Hz: a cutoff of 0.6 Hz is above Nyquist.
        (SonarSlamSettings { prefilter: true, prefilter_cutoff_hz: 0.6, ..Default::default() }, "prefilter_cutoff_hz"),
        (
            SonarSlamSettings { prefilter: true, prefilter_sample_rate_hz: Some(0.0), ..Default::default() },
            "prefilter_sample_rate_hz",
        ),
    ];
    for (settings, field) in cases {
        let e = sonar_slam(&run, &run, &settings).unwrap_err();
        assert_eq!(e.field(), field, "{e}");
    }
    let mut bad = run.clone();
    bad.time[10] = bad.time[9];
    let e = sonar_slam(&bad, &run, &SonarSlamSettings::default()).unwrap_err();
    assert_eq!(
        e,
        BaselineError::Input {
            field: "map_run.time".into(),
            index: Some(10),
            reason: e.to_string().split(": ").nth(1).unwrap().into()
        }
    );
    let mut bad = run.clone();
    bad.attitude = Mat::zeros(49, 3);
    assert_eq!(sonar_slam(&run, &bad, &SonarSlamSettings::default()).unwrap_err().field(), "test_run.attitude");
    let mut bad = run.clone();
    bad.ranges.pop();
    assert_eq!(sonar_slam(&bad, &run, &SonarSlamSettings::default()).unwrap_err().field(), "map_run.ranges");

    // Settings from JSON: defaults for missing fields, unknown fields rejected.
    let s: SonarSlamSettings = serde_json::from_str(r#"{"neighbours": 3, "kalman": {"dvl_noise_std": 0.1}}"#).unwrap();
    assert_eq!(s.neighbours, 3);
    assert_eq!(s.kalman.dvl_noise_std, 0.1);
    assert_eq!(s.kalman.depth_noise_std, KalmanSettings::default().depth_noise_std);
    assert!(serde_json::from_str::<SonarSlamSettings>(r#"{"k": 3}"#).is_err());
}

#[test]
fn scores_serialise() {
    let s = scores(&[1.0, 2.0, 3.0], &[1.0, 2.0, 4.0]).unwrap();
    let json = serde_json::to_value(s).unwrap();
    assert_eq!(json["n"], 3);
    let back: Scores = serde_json::from_value(json).unwrap();
    assert_eq!(back, s);
}

