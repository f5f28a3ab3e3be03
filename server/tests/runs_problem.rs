//! Tests of `sdpgd_server::runs::problem::build_problem` on synthetic runs built here: a vehicle
//! at constant velocity over a known seabed profile, with and without gaps, the variants, model
//! identification from the run, the errors, and one end-to-end solve.

use faer::Mat;

use estimator::sysid;
use sdpgd_server::runs::problem::*;
use sdpgd_server::runs::{GroundTruth, InputKind, Run, Stream, VehicleModel};

mod common;
use common::straight::*;

/// A 30 s straight run north at 1 m/s, 5 m deep: DVL 5 Hz, attitude 10 Hz, commands 10 Hz,
/// ranges 5 Hz (4 beams, beam 0 vertical), depth 5 Hz, ground truth 20 Hz.
fn straight_run() -> Run {
    StraightRun { name: "synthetic straight".into(), beams: 4, ..StraightRun::default() }.build()
}

/// The thesis' mode: a uniform 2 Hz grid, anti-aliased resampling, the `data` noise preset.
fn uniform_2hz() -> ProblemSpec {
    ProblemSpec { rate_hz: Some(2.0), noise: NoisePreset::Data, ..ProblemSpec::default() }
}

#[test]
fn straight_run_gives_the_known_problem() {
    let run = straight_run();
    let b = build_problem(&run, &uniform_2hz()).unwrap();
    let p = &b.problem;
    assert_eq!(b.row_names, vec!["x", "y", "depth"]);
    assert_eq!((p.n_x(), p.n_y()), (6, 3));
    // 2 Hz over the common span [0, 29.8] s.
    assert_eq!(b.times.len(), 60);
    for (k, t) in b.times.iter().enumerate() {
        assert!((t - 0.5 * k as f64).abs() < 1e-12);
    }
    assert_eq!(b.model.source.as_deref(), Some("given"), "auto uses the run's model at the right dt");
    assert!(b.identification.is_none());
    let offset = b.depth_offset.unwrap();
    // The first valid range on the sample times (after the anti-aliasing low-pass).
    assert!((offset - range_at(0.0)).abs() < 1e-4, "offset = the first valid range: {offset}");
    assert_eq!(p.measurements[(0, 2)], 0.0);
    for k in 0..b.times.len() {
        let t = b.times[k];
        // Nominal state follows the model: x̄ = [t, 0, 5, 1, 0, 0].
        let expect = [SPEED * t, 0.0, DEPTH, SPEED, 0.0, 0.0];
        for j in 0..6 {
            assert!((p.nominal_state[(k, j)] - expect[j]).abs() < 1e-9, "x̄[{k}][{j}] = {}", p.nominal_state[(k, j)]);
        }
        // Measurements: dead-reckoned x, y and the range minus the first.
        assert!((p.measurements[(k, 0)] - SPEED * t).abs() < 1e-9, "x[{k}]");
        assert!(p.measurements[(k, 1)].abs() < 1e-12);
        let d = p.measurements[(k, 2)];
        assert!((d - (range_at(t) - range_at(0.0))).abs() < 2e-3, "depth[{k}] = {d}, expected {}", range_at(t) - range_at(0.0));
        assert!((b.to_range(d).unwrap() - range_at(t)).abs() < 2e-3);
        assert!((b.seabed_z(k, d).unwrap() - seabed(SPEED * t)).abs() < 2e-3);
        // Ground truth at the sample times.
        let gt = b.ground_truth.as_ref().unwrap();
        assert!((gt.outputs[(k, 0)] - SPEED * t).abs() < 1e-9);
        assert!((gt.outputs[(k, 2)] - (range_at(t) - offset)).abs() < 2e-3);
        assert!((gt.range[k] - range_at(t)).abs() < 2e-3);
        // Baseline input on the same samples.
        assert!((b.navigation.time[k] - t).abs() < 1e-12);
        assert!((b.navigation.ranges[k] - range_at(t)).abs() < 2e-3);
        assert!((b.navigation.body_velocity[(k, 0)] - SPEED).abs() < 1e-12);
    }
    // The nominal state is the model simulated from the first measured state.
    let a = Mat::from_fn(6, 6, |i, j| b.model.A[i][j]);
    let bm = Mat::from_fn(6, 3, |i, j| b.model.B[i][j]);
    let x0: Vec<f64> = (0..6).map(|j| b.measured_state[(0, j)]).collect();
    let sim = sysid::simulate(&a, &bm, &x0, &b.inputs);
    for k in 0..b.times.len() {
        for j in 0..6 {
            assert_eq!(sim[(k, j)], p.nominal_state[(k, j)]);
        }
    }
    assert!(b.navigation.validate("navigation").is_ok());
    let s = b.summary();
    assert_eq!(s.n_t, 60);
    assert_eq!(s.missing_measurements, 0);
    assert_eq!(s.sampling, Sampling::Uniform { rate_hz: 2.0 });
}

#[test]
fn by_default_the_samples_are_the_beams_own() {
    let run = straight_run();
    let b = build_problem(&run, &ProblemSpec::default()).unwrap();
    let p = &b.problem;
    let r = run.ranges.as_ref().unwrap();
    // The model grid is 2 Hz over the common span [0, 29.8] s, i.e. [0, 29.5]; the sample times
    // are the beam's 5 Hz time stamps inside it.
    let expect: Vec<f64> = r.t.iter().copied().filter(|t| *t <= 29.5 + 1e-9).collect();
    assert_eq!(b.times, expect);
    assert_eq!(b.times.len(), 148);
    assert!(matches!(&b.sampling, Sampling::Recorded { stream, median_rate_hz } if stream == "ranges" && (median_rate_hz - 5.0).abs() < 1e-9));
    assert_eq!(b.model.source.as_deref(), Some("given"), "the run's model is at the 2 Hz model rate");
    let offset = b.depth_offset.unwrap();
    assert_eq!(offset, r.values[0][0].unwrap());
    for (k, &t) in b.times.iter().enumerate() {
        // The depth row is the recorded beam, exactly.
        assert_eq!(p.measurements[(k, 2)], r.values[k][0].unwrap() - offset);
        // x̄ brought to the beam's times (the model's motion is linear: exact).
        let expect = [SPEED * t, 0.0, DEPTH, SPEED, 0.0, 0.0];
        for j in 0..6 {
            assert!((p.nominal_state[(k, j)] - expect[j]).abs() < 1e-9, "x̄[{k}][{j}] = {}", p.nominal_state[(k, j)]);
        }
        assert!((p.measurements[(k, 0)] - SPEED * t).abs() < 1e-9, "x[{k}]");
        assert!((b.inputs[(k, 0)] - SPEED).abs() < 1e-12);
        assert!((b.navigation.ranges[k] - range_at(t)).abs() < 1e-12);
        let gt = b.ground_truth.as_ref().unwrap();
        assert!((gt.range[k] - range_at(t)).abs() < 1e-12);
    }
    // The evidence chose the scales and says so.
    let choice = b.noise_choice.as_ref().expect("noise: evidence is the default");
    assert_eq!(choice.iter().map(|c| c.row.as_str()).collect::<Vec<_>>(), vec!["x", "y", "depth"]);
    for c in choice {
        assert!(c.evidence.log_evidence.is_finite() && c.evidence.evaluations > 10, "{c:?}");
        assert_eq!(c.evidence.criterion, estimator::evidence::Criterion::Evidence);
    }
    assert!(b.noise_note.starts_with("chosen by the evidence"), "{}", b.noise_note);
    // Cross-validation on request: the same rows, the criterion and the GCV score reported, and
    // the choice kept never rougher than the evidence's (the Σ_η ratio to σ_v²).
    let cv = build_problem(&run, &ProblemSpec { noise: NoisePreset::CrossValidation, ..ProblemSpec::default() }).unwrap();
    assert!(cv.noise_note.starts_with("chosen by cross-validation"), "{}", cv.noise_note);
    for (c, e) in cv.noise_choice.as_ref().unwrap().iter().zip(choice) {
        assert_eq!(c.row, e.row);
        assert_eq!(c.evidence.criterion, estimator::evidence::Criterion::CrossValidation);
        assert!(c.evidence.gcv.is_some_and(|g| g.is_finite() && g >= 0.0), "{c:?}");
        let ratio = |r: &estimator::evidence::RowEvidence| r.step_factor / r.sigma_v.powi(2);
        assert!(ratio(&c.evidence) <= ratio(&e.evidence) * (1.0 + 1e-6), "{}: {c:?} vs {e:?}", c.row);
    }
    let s = b.summary();
    assert!((s.rate_hz - 5.0).abs() < 1e-9);
    assert_eq!(s.noise_choice.as_ref().map(|c| c.len()), Some(3));
}

#[test]
fn gaps_and_invalid_ranges_stay_missing() {
    let mut run = straight_run();
    {
        let r = run.ranges.as_mut().unwrap();
        for (k, t) in r.t.clone().iter().enumerate() {
            if *t > 10.0 && *t < 14.0 {
                r.values[k][0] = None; // a 4 s dropout of beam 0
            }
        }
        // Isolated invalid values: range 0 and a range beyond max_range_m; flagged, then
        // interpolated across (0.4 s gaps ≤ max_gap_s).
        r.values[100][0] = Some(0.0); // t = 20.0
        r.values[126][0] = Some(500.0); // t = 25.2
        // A short DVL dropout (0.4 s) is bridged by dead reckoning.
        let d = run.dvl_velocity.as_mut().unwrap();
        d.values[30] = vec![None, None, None];
    }
    let b = build_problem(&run, &uniform_2hz()).unwrap();
    let p = &b.problem;
    for (k, &t) in b.times.iter().enumerate() {
        let d = p.measurements[(k, 2)];
        if t > 10.0 && t < 14.0 {
            assert!(d.is_nan(), "t = {t}: inside the 4 s gap the depth is missing, found {d}");
        } else {
            assert!(d.is_finite(), "t = {t}: valid");
            // Near the gap edges the low-pass sees a shorter run; interior samples are exact.
            if (t - 10.0).abs() > 2.0 && (t - 14.0).abs() > 2.0 {
                assert!((d - (range_at(t) - range_at(0.0))).abs() < 2e-3, "t = {t}: {d}");
            }
        }
        assert!((p.measurements[(k, 0)] - SPEED * t).abs() < 1e-9, "dead reckoning bridged the DVL dropout");
    }
    // t = 20.0 had range 0 (invalid): its value is interpolated from valid neighbours, not 0.
    let k20 = 40;
    assert!((p.measurements[(k20, 2)] - (range_at(20.0) - range_at(0.0))).abs() < 5e-3);
    assert!(b.navigation.ranges[22].is_nan() && b.navigation.ranges[20].is_finite());
    assert_eq!(b.summary().missing_measurements, 7);
    // Recorded sampling: every invalid sample is missing, none is interpolated.
    let rec = build_problem(&run, &ProblemSpec::default()).unwrap();
    let r = run.ranges.as_ref().unwrap();
    for (k, &t) in rec.times.iter().enumerate() {
        let d = rec.problem.measurements[(k, 2)];
        let valid = r.values[k][0].is_some_and(|v| v > 0.0 && v <= 200.0);
        assert_eq!(d.is_finite(), valid, "t = {t}: {d}");
    }
    assert!(rec.problem.measurements[(100, 2)].is_nan() && rec.problem.measurements[(126, 2)].is_nan());
    // A missing first range: the offset is the first valid one.
    let mut run2 = straight_run();
    for k in 0..5 {
        run2.ranges.as_mut().unwrap().values[k][0] = None;
    }
    let b2 = build_problem(&run2, &ProblemSpec { max_gap_s: 0.5, ..uniform_2hz() }).unwrap();
    let first_valid = b2.problem.measurements.col(2).iter().position(|v| v.is_finite()).unwrap();
    assert!(first_valid > 0, "the first samples are missing");
    assert_eq!(b2.problem.measurements[(first_valid, 2)], 0.0);
    assert!((b2.depth_offset.unwrap() - range_at(b2.times[first_valid])).abs() < 2e-3);
}

#[test]
fn spec_json_has_documented_defaults_and_rejects_unknown_fields() {
    let s: ProblemSpec = serde_json::from_str("{}").unwrap();
    assert_eq!(s, ProblemSpec::default());
    assert_eq!(s.rows, vec![OutputRow::X, OutputRow::Y, OutputRow::Depth]);
    assert_eq!(s.rate_hz, None, "the samples as recorded");
    assert_eq!(s.model_rate_hz, 2.0);
    assert_eq!(s.noise, NoisePreset::Evidence);
    let cv: ProblemSpec = serde_json::from_str(r#"{"noise": "cross_validation"}"#).unwrap();
    assert_eq!(cv.noise, NoisePreset::CrossValidation);
    assert!(serde_json::from_str::<ProblemSpec>(r#"{"noise": "gcv"}"#).is_err(), "an unknown preset is refused");
    let s: ProblemSpec = serde_json::from_str(
        r#"{"rows": ["depth"], "input": "control", "rate_hz": 6, "variant": "two_stage", "noise": "thesis", "model": {"identify": "black_box"}}"#,
    )
    .unwrap();
    assert_eq!(s.model, ModelChoice::Identify(sysid::ModelStructure::BlackBox));
    assert_eq!(s.noise, NoisePreset::Thesis);
    assert_eq!(s.rate_hz, Some(6.0));
    assert_eq!(s.input, InputChoice::Control);
    let e = serde_json::from_str::<ProblemSpec>(r#"{"rows": ["x"], "rate": 2}"#).unwrap_err();
    assert!(e.to_string().contains("rate"), "{e}");
    let s: ProblemSpec = serde_json::from_str(r#"{"model": "run"}"#).unwrap();
    assert_eq!(s.model, ModelChoice::Run);
}

#[test]
fn bad_runs_and_specs_give_errors_naming_the_field() {
    let run = straight_run();
    let spec = ProblemSpec::default();
    let field = |r: &Run, s: &ProblemSpec| build_problem(r, s).unwrap_err().field;

    let mut r = run.clone();
    r.dvl_velocity = None;
    assert_eq!(field(&r, &spec), "dvl_velocity");
    let mut r = run.clone();
    r.ranges = None;
    assert_eq!(field(&r, &spec), "ranges");
    // Without the depth row the ranges are not needed.
    assert!(build_problem(&r, &ProblemSpec { rows: vec![OutputRow::X, OutputRow::Y], ..spec.clone() }).is_ok());
    let mut r = run.clone();
    r.ranges.as_mut().unwrap().t[5] = r.ranges.as_ref().unwrap().t[4];
    assert_eq!(field(&r, &spec), "ranges.t[5]", "non-monotonic times");
    assert_eq!(field(&run, &ProblemSpec { variant: Variant::VisualSlam, ..spec.clone() }), "positions");
    assert_eq!(field(&run, &ProblemSpec { input: InputChoice::Control, ..spec.clone() }), "input_kind");
    assert_eq!(field(&run, &ProblemSpec { end_s: Some(0.6), ..spec.clone() }), "problem.end_s", "window too short");
    let mut r = run.clone();
    let rs = r.ranges.as_mut().unwrap();
    rs.t.truncate(4);
    rs.values.truncate(4);
    assert_eq!(field(&r, &spec), "ranges.t", "a stream too short: too few samples");
    assert_eq!(field(&run, &ProblemSpec { rate_hz: Some(0.0), ..spec.clone() }), "problem.rate_hz");
    assert_eq!(field(&run, &ProblemSpec { model_rate_hz: f64::NAN, ..spec.clone() }), "problem.model_rate_hz");
    assert_eq!(field(&run, &ProblemSpec { model_rate_hz: 4.0, model: ModelChoice::Run, ..spec.clone() }), "model.dt");
    assert_eq!(field(&run, &ProblemSpec { estimate_bias: true, ..spec.clone() }), "problem.estimate_bias", "the evidence has no bias");
    assert!(build_problem(&run, &ProblemSpec { estimate_bias: true, noise: NoisePreset::Data, ..spec.clone() }).is_ok());
    assert_eq!(field(&run, &ProblemSpec { rows: vec![OutputRow::X, OutputRow::X], ..spec.clone() }), "problem.rows[1]");
    assert_eq!(field(&run, &ProblemSpec { range_beam: 4, ..spec.clone() }), "problem.range_beam");
    assert_eq!(field(&run, &ProblemSpec { rate_hz: Some(4.0), model: ModelChoice::Run, ..spec.clone() }), "model.dt");
    assert_eq!(field(&run, &ProblemSpec { measurement_std: Some(vec![0.1]), ..spec.clone() }), "problem.measurement_std");
    assert_eq!(field(&run, &ProblemSpec { rows: vec![OutputRow::Depth], variant: Variant::TwoStage, ..spec.clone() }), "problem.variant");
    let mut r = run.clone();
    r.model = None;
    assert_eq!(field(&r, &ProblemSpec { model: ModelChoice::Run, ..spec.clone() }), "model");
    let mut r = run.clone();
    let u = r.inputs.as_mut().unwrap();
    for k in 100..140 {
        u.values[k][0] = None; // 4 s without commands
    }
    assert_eq!(field(&r, &spec), "inputs.values[0]");
    let mut r = run.clone();
    for v in r.ranges.as_mut().unwrap().values.iter_mut() {
        v[0] = Some(-1.0);
    }
    assert_eq!(field(&r, &spec), "ranges.values[0]", "no valid range at all");
}

/// A run driven by varied commands through a known grey-box model at the problem's rate, for
/// identification from the run itself.
fn excited_run() -> (Run, VehicleModel) {
    let dt = 0.5;
    let m = {
        let mut m = model(dt);
        m.A[3][3] = 0.85;
        m.A[4][4] = 0.8;
        m.A[5][5] = 0.75;
        m.A[3][4] = 0.03;
        m.B[3][0] = 0.15;
        m.B[4][2] = 0.3;
        m.B[5][1] = 0.25;
        m
    };
    let n = 400;
    let t: Vec<f64> = (0..n).map(|k| k as f64 * dt).collect();
    let mut u = vec![[0.0; 3]; n];
    for (k, uk) in u.iter_mut().enumerate() {
        let s = k as f64;
        *uk = [1.0 + 0.5 * (0.07 * s).sin() + 0.3 * ((k / 9) % 3) as f64, 0.2 * (0.11 * s).cos(), 0.4 * (0.05 * s + 0.002 * s * s).sin()];
    }
    let mut x = vec![[0.0, 0.0, DEPTH, 1.0, 0.0, 0.0]];
    for k in 0..n - 1 {
        let mut nx = [0.0; 6];
        for i in 0..6 {
            nx[i] = (0..6).map(|j| m.A[i][j] * x[k][j]).sum::<f64>() + (0..3).map(|j| m.B[i][j] * u[k][j]).sum::<f64>();
        }
        x.push(nx);
    }
    // Level attitude, yaw 0: body velocity = world velocity.
    let run = Run {
        name: "synthetic excited".into(),
        input_kind: Some(InputKind::VelocityCommand),
        inputs: Some(Stream::new(&["surge", "heave", "yaw_rate"], t.clone(), u.iter().map(|u| u.to_vec()).collect())),
        dvl_velocity: Some(Stream::new(&["u", "v", "w"], t.clone(), x.iter().map(|x| vec![x[3], x[4], x[5]]).collect())),
        attitude: Some(Stream::new(&["roll", "pitch", "yaw"], t.clone(), t.iter().map(|_| vec![0.0; 3]).collect())),
        ranges: Some(Stream::new(&["beam0"], t.clone(), x.iter().map(|x| vec![seabed(x[0]) - x[2]]).collect())),
        ground_truth: Some(GroundTruth {
            position: Some(Stream::new(&["x", "y", "z"], t.clone(), x.iter().map(|x| vec![x[0], x[1], x[2]]).collect())),
            ..GroundTruth::default()
        }),
        ..Run::default()
    };
    (run, m)
}

#[test]
fn models_identified_from_the_run_recover_the_generating_model() {
    let (run, truth) = excited_run();
    for structure in [sysid::ModelStructure::GreyBox, sysid::ModelStructure::BlackBox] {
        let spec = ProblemSpec { model: ModelChoice::Identify(structure), ..ProblemSpec::default() };
        let b = build_problem(&run, &spec).unwrap();
        let rep = b.identification.as_ref().unwrap();
        assert_eq!(rep.parameters, if structure == sysid::ModelStructure::GreyBox { 18 } else { 72 });
        let val = rep.validation.as_ref().expect("a validation split");
        assert!(val.fit_percent.iter().all(|f| *f > 99.0), "{structure:?} validation fit {:?}", val.fit_percent);
        for i in 0..6 {
            for j in 0..6 {
                assert!((b.model.A[i][j] - truth.A[i][j]).abs() < 1e-4, "{structure:?} A[{i}][{j}] {} vs {}", b.model.A[i][j], truth.A[i][j]);
            }
            for j in 0..3 {
                assert!((b.model.B[i][j] - truth.B[i][j]).abs() < 1e-4, "{structure:?} B[{i}][{j}]");
            }
        }
        assert!(b.model.source.as_deref().unwrap().starts_with("identified from the run"));
        // Auto without a run model identifies a grey box too.
        if structure == sysid::ModelStructure::GreyBox {
            let auto = build_problem(&run, &ProblemSpec::default()).unwrap();
            assert_eq!(auto.identification.as_ref().unwrap().structure, sysid::ModelStructure::GreyBox);
        }
    }
}

#[test]
fn thesis_and_data_noise_presets() {
    let run = straight_run();
    let thesis = build_problem(&run, &ProblemSpec { noise: NoisePreset::Thesis, ..ProblemSpec::default() }).unwrap();
    use estimator::problem::{MeasurementNoise, Prior, StateCovariance};
    match &thesis.problem.state_covariance {
        StateCovariance::Independent { blocks } => assert_eq!(blocks.at(0)[(2, 2)], 5.0),
        other => panic!("thesis: independent Σ_x, got {other:?}"),
    }
    match &thesis.problem.measurement_noise {
        MeasurementNoise::Blocks(b) => assert!((b.at(0)[(2, 2)] - 1e-4).abs() < 1e-15),
        other => panic!("{other:?}"),
    }
    match &thesis.problem.prior {
        Prior::RandomWalk { mean, step_cov, .. } => {
            assert!(mean.col(5).iter().all(|v| *v == 1.0));
            assert_eq!(step_cov.at(0)[(0, 0)], 1.0);
        }
        other => panic!("{other:?}"),
    }
    let data = build_problem(&run, &ProblemSpec { noise: NoisePreset::Data, ..ProblemSpec::default() }).unwrap();
    match &data.problem.state_covariance {
        StateCovariance::Independent { blocks } => {
            let q = blocks.at(0);
            // The nominal state equals the measured one on this run: Σ_x at its floor.
            assert!((0..6).all(|j| (q[(j, j)] - 1e-8).abs() < 1e-12), "Σ_x from the (zero) deviation: {q:?}");
        }
        other => panic!("data: independent Σ_x, got {other:?}"),
    }
    // σ_v floors at 1 mm on noise-free data; the prior for x is centred on e_x.
    match &data.problem.measurement_noise {
        MeasurementNoise::Blocks(b) => assert!((b.at(0)[(0, 0)] - 1e-6).abs() < 1e-12),
        other => panic!("{other:?}"),
    }
    match &data.problem.prior {
        Prior::RandomWalk { mean, .. } => assert!((mean[(0, 0)] - 1.0).abs() < 1e-6 && mean[(0, 1)].abs() < 1e-6),
        other => panic!("{other:?}"),
    }
    assert!(data.noise_note.contains("from the data"));
    // Overrides, used as given by every preset.
    for noise in [NoisePreset::Data, NoisePreset::Evidence, NoisePreset::CrossValidation] {
        let o = build_problem(&run, &ProblemSpec { measurement_std: Some(vec![0.5, 0.5, 0.05]), state_std: Some(vec![0.1; 6]), noise, ..ProblemSpec::default() }).unwrap();
        match (&o.problem.measurement_noise, &o.problem.state_covariance) {
            (MeasurementNoise::Blocks(b), StateCovariance::Independent { blocks }) => {
                assert!((b.at(0)[(2, 2)] - 0.0025).abs() < 1e-15, "{noise:?}");
                assert!((blocks.at(0)[(4, 4)] - 0.01).abs() < 1e-15, "{noise:?}");
            }
            other => panic!("{other:?}"),
        }
    }
    // The evidence: noise-free data put every σ_v at its floor; Σ_x is scaled down.
    let ev = build_problem(&run, &ProblemSpec { noise: NoisePreset::Evidence, ..ProblemSpec::default() }).unwrap();
    for c in ev.noise_choice.as_ref().unwrap() {
        assert!(c.evidence.sigma_v_at_floor, "{c:?}");
        assert_eq!(c.evidence.sigma_v, SIGMA_V_FLOOR);
    }
}

#[test]
fn two_stage_and_visual_slam_variants() {
    let run = straight_run();
    let b = build_problem(&run, &ProblemSpec { variant: Variant::TwoStage, ..ProblemSpec::default() }).unwrap();
    assert_eq!(b.row_names, vec!["x", "y"], "stage 1: the positions");
    assert!(b.depth_measurement.is_some());
    // Stage 2 on "estimated" positions shifted by 0.25 m in x.
    let est = Mat::from_fn(b.times.len(), 2, |k, i| if i == 0 { b.times[k] + 0.25 } else { 0.0 });
    let p2 = b.depth_stage(&est).unwrap();
    assert_eq!(p2.n_y(), 1);
    for k in 0..b.times.len() {
        assert!((p2.nominal_state[(k, 0)] - (b.times[k] + 0.25)).abs() < 1e-12);
        assert_eq!(p2.nominal_state[(k, 2)], b.problem.nominal_state[(k, 2)]);
        assert_eq!(p2.measurements[(k, 0)].to_bits(), b.depth_measurement.as_ref().unwrap()[k].to_bits());
    }
    assert_eq!(b.depth_stage(&Mat::zeros(3, 2)).unwrap_err().field, "estimated");

    // Visual SLAM: the `positions` stream is the x / y measurement.
    let mut r = run.clone();
    let t = times(10.0, 30.0);
    r.positions = Some(Stream::new(&["x", "y", "z"], t.clone(), t.iter().map(|&t| vec![SPEED * t + 0.3, -0.1, DEPTH]).collect()));
    let v = build_problem(&r, &ProblemSpec { variant: Variant::VisualSlam, ..ProblemSpec::default() }).unwrap();
    for k in 0..v.times.len() {
        assert!((v.problem.measurements[(k, 0)] - (SPEED * v.times[k] + 0.3)).abs() < 1e-9);
        assert!((v.problem.measurements[(k, 1)] + 0.1).abs() < 1e-9);
        // The dead-reckoned track is still there, anchored at the ground truth.
        assert!((v.dead_reckoned[(k, 0)] - SPEED * v.times[k]).abs() < 1e-9);
    }
}

#[test]
fn windows_and_rates() {
    let run = straight_run();
    let b = build_problem(&run, &ProblemSpec { rate_hz: Some(6.0), start_s: Some(5.0), end_s: Some(15.0), ..ProblemSpec::default() }).unwrap();
    assert_eq!(b.times.len(), 61);
    assert!((b.times[0] - 5.0).abs() < 1e-12 && (b.times[60] - 15.0).abs() < 1e-9);
    assert_eq!(b.model.source.as_deref().map(|s| s.starts_with("identified")), Some(true), "run model is at 2 Hz; auto identifies at 6 Hz");
    assert!((b.depth_offset.unwrap() - range_at(5.0)).abs() < 2e-3, "offset by the window's first valid range");
    let b = build_problem(&run, &ProblemSpec { max_steps: Some(10), ..ProblemSpec::default() }).unwrap();
    assert_eq!(b.problem.n_t(), 10);
    let b = build_problem(&run, &ProblemSpec { max_steps: Some(10), ..uniform_2hz() }).unwrap();
    assert_eq!(b.problem.n_t(), 10);
    // Recorded sampling in a window: the beam's stamps in [5, 15] s.
    let b = build_problem(&run, &ProblemSpec { start_s: Some(5.0), end_s: Some(15.0), ..ProblemSpec::default() }).unwrap();
    assert_eq!(b.times.len(), 51);
    assert!((b.times[0] - 5.0).abs() < 1e-9 && (b.times[50] - 15.0).abs() < 1e-9);
}

#[test]
fn a_built_problem_solves_end_to_end() {
    use estimator::{Control, SolveSettings, WarmStart};
    let run = straight_run();
    let spec = ProblemSpec { rows: vec![OutputRow::Depth], max_steps: Some(30), ..ProblemSpec::default() };
    let b = build_problem(&run, &spec).unwrap();
    let settings = SolveSettings { warm_start: WarmStart::PriorMean, posterior: false, ..SolveSettings::default() };
    let sol = estimator::solve(&b.problem, &settings, &Control::none(), &|_| {}).unwrap();
    let gt = b.ground_truth.as_ref().unwrap();
    let mut se = 0.0;
    for k in 0..b.times.len() {
        se += (sol.predicted[(k, 0)] - gt.outputs[(k, 0)]).powi(2);
    }
    let rmse = (se / b.times.len() as f64).sqrt();
    eprintln!("end to end: {} steps, depth RMSE vs ground truth {rmse:.2e} m, J = {:.3}", b.times.len(), sol.cost);
    // The seabed varies by about 1 m over the window; the reconstruction must track it.
    assert!(rmse < 0.05, "depth reconstruction RMSE vs ground truth {rmse}");
    assert!(sol.cost.is_finite());
}

#[test]
fn range_spectrum_is_reported() {
    let b = build_problem(&straight_run(), &ProblemSpec::default()).unwrap();
    let s = b.range_spectrum.as_ref().expect("a depth row has a spectrum");
    assert!((s.sample_rate_hz - 5.0).abs() < 1e-9);
    // The seabed profile along the track: 0.3 rad/m at 1 m/s ≈ 0.048 Hz; 99 % of the energy
    // lies well below 1 Hz.
    assert!(s.cutoff_hz > 0.0 && s.cutoff_hz < 0.5, "{s:?}");
    assert!((s.min_sample_rate_hz - 2.0 * s.cutoff_hz).abs() < 1e-12);
    let xy = build_problem(&straight_run(), &ProblemSpec { rows: vec![OutputRow::X], ..ProblemSpec::default() }).unwrap();
    assert!(xy.range_spectrum.is_none());
}

/// The shared thesis recordings (`../shared/data/thesis-runs/` next to the repository), or
/// `SDPGD_THESIS_RUNS`.
fn thesis_runs() -> Option<std::path::PathBuf> {
    let p = std::env::var_os("SDPGD_THESIS_RUNS")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/thesis-runs"));
    p.join("S0.22_D10_R0.5_D0_Test1.bag").exists().then_some(p)
}

#[test]
fn a_recorded_thesis_run_builds_and_solves() {
    use estimator::{Control, SolveSettings, WarmStart};
    use sdpgd_server::runs::import::{ImportOptions, import};
    let Some(dir) = thesis_runs() else {
        eprintln!("SKIPPED a_recorded_thesis_run_builds_and_solves: ../shared/data/thesis-runs not found (set SDPGD_THESIS_RUNS)");
        return;
    };
    let bytes = std::fs::read(dir.join("S0.22_D10_R0.5_D0_Test1.bag")).unwrap();
    let run = import(&bytes, &ImportOptions::default()).unwrap().run;
    let b = build_problem(&run, &ProblemSpec::default()).unwrap();
    let n_t = b.times.len();
    assert!(n_t > 300, "50-60 s at the beam's 6.7 Hz, found {n_t}");
    let gt = b.ground_truth.as_ref().expect("pose_gt is in the bag");
    // Dead reckoning (DVL + IMU) against pose_gt, and the range against itself (noise-free).
    let dr_err = (0..n_t)
        .filter(|&k| b.dead_reckoned[(k, 0)].is_finite() && gt.position[(k, 0)].is_finite())
        .map(|k| ((b.dead_reckoned[(k, 0)] - gt.position[(k, 0)]).powi(2) + (b.dead_reckoned[(k, 1)] - gt.position[(k, 1)]).powi(2)).sqrt())
        .fold(0.0f64, f64::max);
    let rep = b.identification.as_ref().unwrap();
    let spec = b.range_spectrum.as_ref().unwrap();
    eprintln!(
        "D0_Test1: n_T = {n_t}, depth offset {:.3} m, max dead-reckoning error {dr_err:.3} m, identified grey box fit % {:?} (validation {:?}), \
         range spectrum: 99 % below {:.3} Hz → min rate {:.3} Hz (beam at {:.2} Hz)",
        b.depth_offset.unwrap(),
        rep.identification.fit_percent,
        rep.validation.as_ref().map(|v| v.fit_percent.clone()),
        spec.cutoff_hz,
        spec.min_sample_rate_hz,
        spec.sample_rate_hz
    );
    assert!(dr_err < 5.0, "dead reckoning {dr_err} m off pose_gt");
    assert_eq!(b.problem.measurements[(b.problem.measurements.col(2).iter().position(|v| v.is_finite()).unwrap(), 2)], 0.0);
    // Depth row only, solved end to end from the prior mean.
    let depth = build_problem(&run, &ProblemSpec { rows: vec![OutputRow::Depth], ..ProblemSpec::default() }).unwrap();
    let settings = SolveSettings { warm_start: WarmStart::PriorMean, posterior: false, ..SolveSettings::default() };
    let sol = estimator::solve(&depth.problem, &settings, &Control::none(), &|_| {}).unwrap();
    // The bag's beam ranges are noise-free (README), and the importer stores no separate
    // ground-truth ranges, so the recorded range − offset is the reference here.
    let truth = depth.depth_measurement.as_ref().unwrap();
    let pairs: Vec<(f64, f64)> = (0..depth.times.len())
        .map(|k| (sol.predicted[(k, 0)], truth[k]))
        .filter(|(a, b)| a.is_finite() && b.is_finite())
        .collect();
    let rmse = (pairs.iter().map(|(a, b)| (a - b).powi(2)).sum::<f64>() / pairs.len() as f64).sqrt();
    eprintln!("D0_Test1 depth row: {} steps, RMSE of C_k x̄_k vs the recorded range − offset {rmse:.3e} m", depth.times.len());
    assert!(rmse.is_finite() && rmse <= 0.005, "σ = 0: the samples as recorded with the evidence's scales come back within 5 mm, found {rmse}");
    // The same with the service's default solver settings (SDP warm start, GD, posterior),
    // both reconstructions.
    let sol_d = estimator::solve(&depth.problem, &SolveSettings::default(), &Control::none(), &|_| {}).unwrap();
    for (name, m) in [("C_k x̄_k", &sol_d.predicted), ("smoothed", &sol_d.smoothed)] {
        let p: Vec<f64> = (0..depth.times.len()).filter(|&k| truth[k].is_finite()).map(|k| (m[(k, 0)] - truth[k]).powi(2)).collect();
        let r = (p.iter().sum::<f64>() / p.len() as f64).sqrt();
        eprintln!("D0_Test1 depth row, default settings: RMSE of {name} {r:.3e} m");
        assert!(r <= 0.005, "{name}: {r}");
    }
    // The thesis' noise settings on the same samples, for comparison (method note §8).
    let thesis = build_problem(&run, &ProblemSpec { rows: vec![OutputRow::Depth], noise: NoisePreset::Thesis, ..ProblemSpec::default() }).unwrap();
    let sol_t = estimator::solve(&thesis.problem, &settings, &Control::none(), &|_| {}).unwrap();
    let rmse_t = {
        let p: Vec<f64> = (0..thesis.times.len())
            .filter(|&k| truth[k].is_finite())
            .map(|k| (sol_t.predicted[(k, 0)] - truth[k]).powi(2))
            .collect();
        (p.iter().sum::<f64>() / p.len() as f64).sqrt()
    };
    let rmse_ts = {
        let p: Vec<f64> = (0..thesis.times.len())
            .filter(|&k| truth[k].is_finite())
            .map(|k| (sol_t.smoothed[(k, 0)] - truth[k]).powi(2))
            .collect();
        (p.iter().sum::<f64>() / p.len() as f64).sqrt()
    };
    eprintln!("D0_Test1 depth row, thesis noise settings: RMSE of C_k x̄_k {rmse_t:.3e} m, of the smoothed reconstruction {rmse_ts:.3e} m");
    assert!(rmse_t.is_finite());
}

/// The built-in Desistek SAGA profile's beam directions are the recorded vehicle's: its fore
/// (dvl_sonar0) and aft (dvl_sonar2) beams trace one seabed line on a straight run, so on a
/// noise-free recording their footprints agree to about 6 cm (robust std). (With the Janus "x" the profile
/// had before, the two never fell on one line and the nearest pair, 0 and 1, disagreed by
/// 0.36 m; issue 16, docs/experiments/issue16-redundancy.md.)
#[test]
fn the_saga_profile_puts_the_fore_and_aft_beams_on_one_seabed_line() {
    use estimator::footprint::{footprint, track_agreement};
    use sdpgd_server::runs::import::{ImportOptions, import};
    let Some(dir) = thesis_runs() else {
        eprintln!("SKIPPED the_saga_profile_puts_the_fore_and_aft_beams_on_one_seabed_line: ../shared/data/thesis-runs not found (set SDPGD_THESIS_RUNS)");
        return;
    };
    let bytes = std::fs::read(dir.join("S0.22_D10_R0.5_D0_Test1.bag")).unwrap();
    let run = import(&bytes, &ImportOptions::default()).unwrap().run;
    let b = build_problem(&run, &ProblemSpec::default()).unwrap();
    let gt = b.ground_truth.as_ref().expect("pose_gt is in the bag");
    let ranges = run.ranges.as_ref().unwrap();
    let dirs = run.beam_directions.as_ref().expect("the profile gives the beams' directions");
    let feet = |c: usize| -> Vec<[f64; 3]> {
        (0..b.times.len())
            .map(|k| {
                let i = ranges.t.partition_point(|s| *s < b.times[k] - 1e-6);
                let r = ranges.values.get(i).filter(|_| (ranges.t[i] - b.times[k]).abs() < 1e-6).and_then(|row| row[c]).unwrap_or(f64::NAN);
                footprint([gt.position[(k, 0)], gt.position[(k, 1)], gt.position[(k, 2)]], b.attitude[k], dirs[c], r)
            })
            .collect()
    };
    let (fore, aft) = (feet(0), feet(2));
    let (sigma, n) = track_agreement(&fore, &aft, 0.5, 0.5).expect("the aft beam's footprints fall on the fore beam's track");
    eprintln!("D0_Test1: fore/aft beam footprints agree to {sigma:.4} m (robust std of {n} elevation differences)");
    assert!(n > 250 && sigma < 0.1, "fore/aft agreement {sigma} m from {n} pairs");
}
