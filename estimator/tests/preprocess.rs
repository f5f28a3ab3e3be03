//! Tests of `estimator::preprocess`: interpolation and gaps, anti-aliasing, the spectral check,
//! frames and dead reckoning, flagging. Deterministic signals only.

use std::f64::consts::PI;

use estimator::preprocess::*;

fn grid(t0: f64, rate: f64, n: usize) -> Vec<f64> {
    (0..n).map(|k| t0 + k as f64 / rate).collect()
}

#[test]
fn interpolate_is_exact_on_lines_and_never_fills_long_gaps() {
    let t: Vec<f64> = vec![0.0, 0.4, 1.1, 1.5, 4.0, 4.3];
    let v: Vec<f64> = t.iter().map(|t| 2.0 * t - 1.0).collect();
    let mut v_gap = v.clone();
    v_gap[2] = f64::NAN; // a missing sample: 0.4 → 1.5 is still a 1.1 s gap
    let targets = vec![-0.1, 0.0, 0.2, 1.0, 1.5, 2.0, 4.1, 4.3, 4.5];
    let out = interpolate(&t, &v_gap, &targets, 2.0).unwrap();
    let expect = |x: f64| 2.0 * x - 1.0;
    assert!(out[0].is_nan(), "before the first sample: missing");
    assert!((out[1] - expect(0.0)).abs() < 1e-12);
    assert!((out[2] - expect(0.2)).abs() < 1e-12);
    assert!((out[3] - expect(1.0)).abs() < 1e-12, "across the missing sample (gap 1.1 s ≤ 2 s)");
    assert!((out[4] - expect(1.5)).abs() < 1e-12, "exact sample");
    assert!(out[5].is_nan(), "inside the 2.5 s gap 1.5 → 4.0: missing, never made up");
    assert!((out[6] - expect(4.1)).abs() < 1e-12);
    assert!((out[7] - expect(4.3)).abs() < 1e-12, "the last sample");
    assert!(out[8].is_nan(), "after the last sample");
    // With a tighter gap threshold the 1.1 s gap is missing as well.
    let out = interpolate(&t, &v_gap, &[1.0], 1.0).unwrap();
    assert!(out[0].is_nan());
}

#[test]
fn interpolate_rejects_bad_input_with_field_names() {
    let e = interpolate(&[0.0, 1.0], &[1.0], &[0.5], 1.0).unwrap_err();
    assert_eq!(e.field(), "values");
    let e = interpolate(&[0.0, 1.0, 1.0], &[1.0, 2.0, 3.0], &[0.5], 1.0).unwrap_err();
    assert_eq!(e.field(), "t[2]");
    let e = uniform_times(0.0, 1.0, 0.0).unwrap_err();
    assert_eq!(e.field(), "rate_hz");
}

#[test]
fn uniform_times_and_common_span() {
    let t = uniform_times(1.0, 3.0, 2.0).unwrap();
    assert_eq!(t, vec![1.0, 1.5, 2.0, 2.5, 3.0]);
    assert_eq!(common_span(&[(0.0, 10.0), (1.5, 12.0), (0.2, 9.0)]), Some((1.5, 9.0)));
    assert_eq!(common_span(&[(0.0, 1.0), (2.0, 3.0)]), None);
}

#[test]
fn anti_aliasing_removes_what_decimation_would_fold_back() {
    // 50 Hz signal: a slow 0.1 Hz wave plus a 4.1 Hz component, resampled to 2 Hz.
    // Without the low-pass the 4.1 Hz part aliases to 0.1 Hz and survives at full amplitude.
    let fs = 50.0;
    let t = grid(0.0, fs, 3000);
    let slow = |t: f64| (2.0 * PI * 0.1 * t).sin();
    let v: Vec<f64> = t.iter().map(|&t| slow(t) + 0.5 * (2.0 * PI * 4.1 * t).sin()).collect();
    let targets = uniform_times(5.0, 55.0, 2.0).unwrap();
    let with = resample(&t, &v, &targets, &ResampleOptions::new(2.0)).unwrap();
    let without = resample(&t, &v, &targets, &ResampleOptions { anti_alias: false, ..ResampleOptions::new(2.0) }).unwrap();
    let err = |x: &[f64]| x.iter().zip(&targets).map(|(a, &t)| (a - slow(t)).abs()).fold(0.0, f64::max);
    assert!(err(&with) < 0.02, "anti-aliased error {}", err(&with));
    assert!(err(&without) > 0.3, "without the filter the alias is there: {}", err(&without));
}

#[test]
fn lowpass_is_zero_phase_and_keeps_gaps() {
    let fs = 20.0;
    let t = grid(0.0, fs, 800);
    let mut v: Vec<f64> = t.iter().map(|&t| (2.0 * PI * 0.2 * t).sin()).collect();
    for x in v.iter_mut().take(420).skip(400) {
        *x = f64::NAN;
    }
    let f = lowpass_zero_phase(&t, &v, 2.0, 4).unwrap();
    for k in 0..800 {
        if (400..420).contains(&k) {
            assert!(f[k].is_nan(), "gap stays missing at {k}");
        } else if !(k < 30 || (370..450).contains(&k) || k > 770) {
            // Far from the ends of the runs: passband, no delay.
            assert!((f[k] - v[k]).abs() < 1e-3, "k = {k}: {} vs {}", f[k], v[k]);
        }
    }
    // And it really filters: a 5 Hz component is attenuated strongly.
    let hf: Vec<f64> = t.iter().map(|&t| (2.0 * PI * 5.0 * t).sin()).collect();
    let g = lowpass_zero_phase(&t, &hf, 1.0, 4).unwrap();
    let amp = g[200..600].iter().fold(0.0f64, |m, x| m.max(x.abs()));
    assert!(amp < 1e-3, "5 Hz through a 1 Hz low-pass: {amp}");
}

#[test]
fn periodogram_satisfies_parseval_and_finds_the_band() {
    let fs = 6.0;
    let n = 600;
    let t = grid(0.0, fs, n);
    // Two tones on exact bins: 0.3 Hz (bin 30) carrying 99.5 % of the energy, 1.2 Hz the rest.
    let a1 = 1.0;
    let a2 = (0.005f64 / 0.995).sqrt();
    let v: Vec<f64> = t.iter().map(|&t| a1 * (2.0 * PI * 0.3 * t).sin() + a2 * (2.0 * PI * 1.2 * t).cos()).collect();
    let p = periodogram(&v, fs, Detrend::None).unwrap();
    let e: f64 = v.iter().map(|x| x * x).sum();
    let ep: f64 = p.power.iter().sum();
    assert!((e - ep).abs() < 1e-9 * e, "Parseval: {e} vs {ep}");
    assert_eq!(p.frequencies.len(), n / 2 + 1);
    let r = spectral_check(&v, fs, 0.99, Detrend::Mean).unwrap();
    assert!((r.cutoff_hz - 0.3).abs() < 1e-9, "99 % below 0.3 Hz, got {}", r.cutoff_hz);
    assert!((r.min_sample_rate_hz - 0.6).abs() < 1e-9);
    assert!((r.peak_hz - 0.3).abs() < 1e-9);
    let r = spectral_check(&v, fs, 0.999, Detrend::Mean).unwrap();
    assert!((r.cutoff_hz - 1.2).abs() < 1e-9, "99.9 % needs the 1.2 Hz tone, got {}", r.cutoff_hz);
    assert!((r.min_sample_rate_hz - 2.4).abs() < 1e-9);
}

#[test]
fn linear_detrend_removes_a_slope_before_the_spectrum() {
    let fs = 4.0;
    let v: Vec<f64> = (0..400).map(|k| 0.05 * k as f64 + 1e-3 * (2.0 * PI * 1.0 * k as f64 / fs).sin()).collect();
    let r = spectral_check(&v, fs, 0.99, Detrend::Linear).unwrap();
    assert!((r.cutoff_hz - 1.0).abs() < 0.02, "the ripple's frequency, not the ramp: {}", r.cutoff_hz);
    let r_mean = spectral_check(&v, fs, 0.99, Detrend::Mean).unwrap();
    // Without removing the slope the ramp's leakage (about 1/f² energy) decides the band.
    assert!((r_mean.cutoff_hz - 1.0).abs() > 0.2, "the ramp decides the band: {}", r_mean.cutoff_hz);
}

#[test]
fn spectral_check_rejects_missing_values_and_bad_fractions() {
    let e = spectral_check(&[1.0, 2.0, f64::NAN, 1.0, 2.0], 1.0, 0.99, Detrend::Mean).unwrap_err();
    assert_eq!(e.field(), "values[2]");
    let e = spectral_check(&[1.0, 2.0, 3.0, 1.0, 2.0], 1.0, 1.5, Detrend::Mean).unwrap_err();
    assert_eq!(e.field(), "energy_fraction");
    assert_eq!(longest_valid_run(&[f64::NAN, 1.0, 2.0, f64::NAN, 1.0, 2.0, 3.0, f64::NAN]), (4, 7));
}

fn det(r: &Mat3) -> f64 {
    r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1]) - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0])
}

#[test]
fn rotation_is_orthonormal_and_follows_zyx() {
    let r = rotation_body_to_world(0.3, -0.2, 2.5);
    for i in 0..3 {
        for j in 0..3 {
            let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
            assert!((d - if i == j { 1.0 } else { 0.0 }).abs() < 1e-14);
        }
    }
    assert!((det(&r) - 1.0).abs() < 1e-14);
    let e = euler_from_rotation(&r);
    assert!((e[0] - 0.3).abs() < 1e-12 && (e[1] + 0.2).abs() < 1e-12 && (e[2] - 2.5).abs() < 1e-12);
    // Yaw 90°: forward points east (NED y); pitch up 90°... small: forward gets negative z (up).
    let v = rotate(&rotation_body_to_world(0.0, 0.0, PI / 2.0), [1.0, 0.0, 0.0]);
    assert!((v[0]).abs() < 1e-15 && (v[1] - 1.0).abs() < 1e-15);
    let v = rotate(&rotation_body_to_world(0.0, 0.1, 0.0), [1.0, 0.0, 0.0]);
    assert!(v[2] < 0.0, "nose up: forward motion goes up (negative NED z)");
    // Roll right: the body's y (right) axis tilts down.
    let v = rotate(&rotation_body_to_world(0.1, 0.0, 0.0), [0.0, 1.0, 0.0]);
    assert!(v[2] > 0.0);
}

#[test]
fn ned_enu_conversions_are_consistent() {
    let p = [1.0, 2.0, 3.0];
    assert_eq!(ned_to_enu(p), [2.0, 1.0, -3.0]);
    assert_eq!(enu_to_ned(ned_to_enu(p)), p);
    let a = [0.2, -0.3, 1.1];
    let e = attitude_ned_to_enu(a);
    // A velocity seen in both conventions: v_enu = T R_ned v_frd = R_enu v_flu.
    let v_frd = [0.7, -0.4, 0.2];
    let v_flu = [v_frd[0], -v_frd[1], -v_frd[2]];
    let lhs = ned_to_enu(rotate(&rotation_body_to_world(a[0], a[1], a[2]), v_frd));
    let rhs = rotate(&rotation_body_to_world(e[0], e[1], e[2]), v_flu);
    for j in 0..3 {
        assert!((lhs[j] - rhs[j]).abs() < 1e-12, "{lhs:?} vs {rhs:?}");
    }
    let back = attitude_enu_to_ned(e);
    for j in 0..3 {
        assert!((wrap_angle(back[j] - a[j])).abs() < 1e-12);
    }
    // Level heading north in NED is yaw π/2 in ENU.
    assert!((attitude_ned_to_enu([0.0, 0.0, 0.0])[2] - PI / 2.0).abs() < 1e-12);
}

#[test]
fn dead_reckoning_integrates_exactly_and_handles_gaps() {
    // Constant surge 1 m/s, heading 30°, level: a straight line.
    let t = grid(0.0, 5.0, 51);
    let yaw = PI / 6.0;
    let v = vec![[1.0, 0.0, 0.0]; 51];
    let a = vec![[0.0, 0.0, yaw]; 51];
    let dr = dead_reckon(&t, &v, &a, [10.0, -2.0, 5.0], 1.0).unwrap();
    let end = dr.positions[50];
    assert!((end[0] - (10.0 + 10.0 * yaw.cos())).abs() < 1e-12);
    assert!((end[1] - (-2.0 + 10.0 * yaw.sin())).abs() < 1e-12);
    assert!((end[2] - 5.0).abs() < 1e-12);
    assert_eq!(dr.lost_at, None);

    // Turning at a constant yaw rate: explicit Euler p_{k+1} = p_k + R_k v Δt, checked step by step.
    let rate = 0.2;
    let a: Vec<[f64; 3]> = t.iter().map(|&t| [0.0, 0.0, rate * t]).collect();
    let dr = dead_reckon(&t, &v, &a, [0.0; 3], 1.0).unwrap();
    let mut p = [0.0f64; 3];
    for k in 0..50 {
        p[0] += (rate * t[k]).cos() * 0.2;
        p[1] += (rate * t[k]).sin() * 0.2;
    }
    assert!((dr.positions[50][0] - p[0]).abs() < 1e-12 && (dr.positions[50][1] - p[1]).abs() < 1e-12);

    // A short gap (0.6 s) is bridged by interpolating the world velocity: still exact on a line.
    let mut vg = vec![[1.0, 0.0, 0.0]; 51];
    vg[20] = [f64::NAN; 3];
    vg[21] = [f64::NAN; 3];
    let a = vec![[0.0, 0.0, 0.0]; 51];
    let dr = dead_reckon(&t, &vg, &a, [0.0; 3], 1.0).unwrap();
    assert!((dr.positions[50][0] - 10.0).abs() < 1e-12);
    assert_eq!(dr.lost_at, None);
    // A long gap (1.2 s > 1 s): the track is lost from there on, never made up.
    for x in vg.iter_mut().take(25).skip(20) {
        *x = [f64::NAN; 3];
    }
    let dr = dead_reckon(&t, &vg, &a, [0.0; 3], 1.0).unwrap();
    assert_eq!(dr.lost_at, Some(21));
    assert!((dr.positions[20][0] - 4.0).abs() < 1e-12);
    assert!(dr.positions[21][0].is_nan() && dr.positions[50][0].is_nan());

    let e = dead_reckon(&t, &v[..10], &a, [0.0; 3], 1.0).unwrap_err();
    assert_eq!(e.field(), "velocity_body");
}

#[test]
fn flagging_marks_invalid_values_missing() {
    let mut r = vec![5.0, 0.0, -1.0, f64::INFINITY, 120.0, 99.0, f64::NAN];
    let n = flag_ranges(&mut r, 100.0);
    assert_eq!(n, 5);
    assert_eq!(r[0], 5.0);
    assert_eq!(r[5], 99.0);
    assert!(r[1].is_nan() && r[2].is_nan() && r[3].is_nan() && r[4].is_nan() && r[6].is_nan());
    let mut v = vec![1.0, f64::NEG_INFINITY, 2.0];
    assert_eq!(flag_non_finite(&mut v), 1);
    assert!(v[1].is_nan());
}

#[test]
fn unwrap_keeps_angles_continuous() {
    let a = vec![3.0, -3.1, -2.9, f64::NAN, 3.1];
    let u = unwrap_angles(&a);
    assert!((u[1] - (-3.1 + 2.0 * PI)).abs() < 1e-12);
    assert!(u[3].is_nan());
    assert!((u[4] - 3.1).abs() < 1e-12, "3.1 is near the unwrapped −2.9 + 2π");
    assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
}

#[test]
fn resampling_at_the_stream_rate_does_not_filter() {
    // A 2 Hz stream resampled to its own 2 Hz grid: samples come back exactly (no low-pass
    // when not decimating), including content near the Nyquist frequency.
    let t = grid(0.0, 2.0, 100);
    let v: Vec<f64> = t.iter().map(|&t| (2.0 * PI * 0.9 * t).sin() + 0.1 * t).collect();
    let out = resample(&t, &v, &t, &ResampleOptions::new(2.0)).unwrap();
    for k in 0..100 {
        assert!((out[k] - v[k]).abs() < 1e-12);
    }
}

#[test]
fn resample_noise_gain_is_one_without_filtering_and_matches_the_butterworth_bandwidth() {
    // Same grid, no decimation: the chain is the identity on white noise.
    let t = grid(0.0, 2.0, 400);
    let mask = vec![1.0; t.len()];
    let g = resample_noise_gain(&t, &mask, &t, &ResampleOptions::new(2.0), 4, 7).unwrap();
    assert!((g - 1.0).abs() < 1e-12, "{g}");
    // 20/3 Hz → 2 Hz: the 4th-order zero-phase low-pass at 0.8 Hz passes a fraction
    // 0.898·f_c/(f_s/2) of white noise's variance (the bandwidth of |H|⁴ for a Butterworth).
    let fs = 20.0 / 3.0;
    let t = grid(0.0, fs, 3000);
    let targets = uniform_times(1.0, 440.0, 2.0).unwrap();
    let mask = vec![1.0; t.len()];
    let g = resample_noise_gain(&t, &mask, &targets, &ResampleOptions::new(2.0), 16, 7).unwrap();
    let expected = (0.898 * 0.8 / (fs / 2.0)).sqrt();
    assert!((g / expected - 1.0).abs() < 0.08, "gain {g}, expected about {expected}");
    // Deterministic for the seed.
    assert_eq!(g, resample_noise_gain(&t, &mask, &targets, &ResampleOptions::new(2.0), 16, 7).unwrap());
    // Missing samples stay missing; a mask of the wrong length names the field.
    let e = resample_noise_gain(&t, &mask[1..], &targets, &ResampleOptions::new(2.0), 1, 7).unwrap_err();
    assert!(e.to_string().contains("mask"), "{e}");
}
