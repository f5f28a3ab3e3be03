//! Tests of the JSON problem format (`estimator::format`, `docs/problem-format.md`).
//!
//! Reference-problem tests read `/work/shared/data/reference-problems` through
//! `CARGO_MANIFEST_DIR/../../shared/data/reference-problems` and are skipped, with a printed
//! message, when it is absent.

use std::path::PathBuf;

use estimator::format::{
    self, CovarianceModel, FormatError, ParsedProblem, Structure, dense_measurement_noise, dense_prior,
    dense_state_covariance, parse_problem, parse_problem_str, parse_problem_with, problem_to_reference_json,
    problem_to_structured_json, solution_to_json, with_covariance_model,
};
use estimator::problem::{MeasurementNoise, PerStep, Prior, Problem, SdpScaling, StateCovariance};
use estimator::result::{CostTerms, Estimate, Evaluator, SdpReport, Solution, StopReason, Timings};
use faer::Mat;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

// ------------------------------------------------------------------------------------------
// Helpers
// ------------------------------------------------------------------------------------------

fn reference_dir() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/reference-problems");
    if dir.is_dir() {
        Some(dir)
    } else {
        println!(
            "SKIPPED: reference problems not found at {} (CI lays them out there)",
            dir.display()
        );
        None
    }
}

fn load(name: &str) -> Option<Value> {
    let dir = reference_dir()?;
    let text = std::fs::read_to_string(dir.join(name)).unwrap_or_else(|e| panic!("reading {name}: {e}"));
    Some(serde_json::from_str(&text).expect("reference problem is valid JSON"))
}

fn rows(v: &Value) -> Mat<f64> {
    let r = v.as_array().unwrap();
    let c = r[0].as_array().unwrap().len();
    Mat::from_fn(r.len(), c, |i, j| r[i][j].as_f64().unwrap())
}

fn max_abs(m: &Mat<f64>) -> f64 {
    let mut s: f64 = 0.0;
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            s = s.max(m[(i, j)].abs());
        }
    }
    s
}

/// max|a − b| / max|b|.
fn rel_err(a: &Mat<f64>, b: &Mat<f64>) -> f64 {
    assert_eq!((a.nrows(), a.ncols()), (b.nrows(), b.ncols()), "shapes differ");
    let mut d: f64 = 0.0;
    for j in 0..a.ncols() {
        for i in 0..a.nrows() {
            d = d.max((a[(i, j)] - b[(i, j)]).abs());
        }
    }
    d / max_abs(b).max(f64::MIN_POSITIVE)
}

fn eye(n: usize) -> Mat<f64> {
    Mat::from_fn(n, n, |i, j| if i == j { 1.0 } else { 0.0 })
}

fn diag(d: &[f64]) -> Mat<f64> {
    Mat::from_fn(d.len(), d.len(), |i, j| if i == j { d[i] } else { 0.0 })
}

/// Independent oracle for the propagated model: Σ_x = 𝒜 Σ_wx 𝒜ᵀ with the lifted block
/// lower-triangular 𝒜 (𝒜_{i,j} = A_{i−1}⋯A_j) and Σ_wx = blockdiag(Σ_x0, Σ_w,0, …).
fn lifted_sigma_x(a: &[Mat<f64>], initial: &Mat<f64>, q: &[Mat<f64>], n_t: usize) -> Mat<f64> {
    let n_x = initial.nrows();
    let n = n_t * n_x;
    let mut lifted = Mat::<f64>::zeros(n, n);
    for j in 0..n_t {
        let mut b = eye(n_x);
        for i in j..n_t {
            if i > j {
                b = &a[i - 1] * &b;
            }
            for r in 0..n_x {
                for c in 0..n_x {
                    lifted[(i * n_x + r, j * n_x + c)] = b[(r, c)];
                }
            }
        }
    }
    let mut wx = Mat::<f64>::zeros(n, n);
    for k in 0..n_t {
        let blk = if k == 0 { initial } else { &q[k - 1] };
        for r in 0..n_x {
            for c in 0..n_x {
                wx[(k * n_x + r, k * n_x + c)] = blk[(r, c)];
            }
        }
    }
    &(&lifted * &wx) * lifted.transpose()
}

fn per_step_list(ps: &PerStep<Mat<f64>>, n: usize) -> Vec<Mat<f64>> {
    (0..n).map(|k| ps.at(k).clone()).collect()
}

fn expect_err(v: &Value) -> FormatError {
    match parse_problem(v) {
        Ok(_) => panic!(
            "expected an error for {}",
            serde_json::to_string(v).unwrap().chars().take(300).collect::<String>()
        ),
        Err(e) => e,
    }
}

/// A complete structured problem: n_T steps, n_x = 2 (position, velocity), n_y = 2, one input,
/// propagated state noise, one missing measurement at step 1.
fn base_structured(n_t: usize) -> Value {
    let measurements: Vec<Value> = (0..n_t)
        .map(|k| {
            let t = k as f64 * 0.5;
            if k == 1 {
                json!([t.sin(), null])
            } else {
                json!([t.sin(), 1.0 + t.cos()])
            }
        })
        .collect();
    let inputs: Vec<Value> = (0..n_t).map(|k| json!([0.1 * (k % 3) as f64])).collect();
    let time: Vec<f64> = (0..n_t).map(|k| k as f64 * 0.5).collect();
    json!({
        "name": "test problem",
        "measurements": measurements,
        "time": time,
        "system": { "A": [[1.0, 0.5], [0.0, 1.0]], "B": [[0.125], [0.5]], "dt": 0.5 },
        "inputs": inputs,
        "initial_state": [0.0, 1.0],
        "state_noise": { "model": "propagated", "initial": { "diagonal": [0.01, 0.02] }, "process_noise": 0.001 },
        "measurement_noise": [[0.01, 0.002], [0.002, 0.02]],
        "prior": {
            "kind": "random_walk",
            "initial_mean": [1.0, 0.0, 0.0, 1.0],
            "drift": [0.0, 0.01, 0.0, 0.0],
            "initial_cov": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
            "step_cov": { "diagonal": [0.1, 0.1, 0.1, 0.1] }
        },
        "estimate_bias": true,
        "sdp": { "desired_snr": 20.0 }
    })
}

/// A random propagated problem with time-varying A_k, Σ_w,k, Σ_v,k and Σ_η,k (seeded).
fn random_propagated(seed: u64, n_t: usize, n_x: usize, n_y: usize) -> Problem {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut spd = |n: usize, scale: f64| {
        let g = Mat::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
        let mut m = &g * g.transpose();
        for i in 0..n {
            m[(i, i)] += 0.5;
        }
        Mat::from_fn(n, n, |i, j| scale * 0.5 * (m[(i, j)] + m[(j, i)]))
    };
    let initial = spd(n_x, 0.1);
    let q: Vec<Mat<f64>> = (0..n_t - 1).map(|_| spd(n_x, 0.05)).collect();
    let v: Vec<Mat<f64>> = (0..n_t).map(|_| spd(n_y, 0.02)).collect();
    let n_theta = n_y * n_x;
    let c0 = spd(n_theta, 1.0);
    let eta: Vec<Mat<f64>> = (0..n_t - 1).map(|_| spd(n_theta, 0.1)).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37);
    let a: Vec<Mat<f64>> = (0..n_t - 1)
        .map(|_| {
            Mat::from_fn(
                n_x,
                n_x,
                |i, j| if i == j { 0.9 } else { 0.0 } + rng.random_range(-0.2..0.2),
            )
        })
        .collect();
    let nominal = Mat::from_fn(n_t, n_x, |_, _| rng.random_range(-2.0..2.0));
    let y = Mat::from_fn(n_t, n_y, |k, i| {
        if (k + i) % 7 == 3 {
            f64::NAN
        } else {
            rng.random_range(-1.0..1.0)
        }
    });
    let mean = Mat::from_fn(n_t, n_theta, |_, _| rng.random_range(-1.0..1.0));
    Problem::new(
        nominal,
        y,
        MeasurementNoise::Blocks(PerStep::Varying(v)),
        StateCovariance::Propagated {
            transition: PerStep::Varying(a),
            initial,
            process_noise: PerStep::Varying(q),
        },
        Prior::RandomWalk {
            mean,
            initial_cov: c0,
            step_cov: PerStep::Varying(eta),
        },
        true,
        SdpScaling {
            desired_snr: 25.0,
            matrix_scale: None,
        },
    )
    .expect("random problem is valid")
}

fn structure(form: &str, state: &str, noise: &str, prior: &str) -> Structure {
    Structure {
        form: form.into(),
        state_covariance: state.into(),
        measurement_noise: noise.into(),
        prior: prior.into(),
    }
}

// ------------------------------------------------------------------------------------------
// Reference problems (shared data)
// ------------------------------------------------------------------------------------------

/// Checks common to every reference problem: the recognised matrices rebuild the dense ones.
fn check_rebuild(v: &Value, parsed: &ParsedProblem) {
    let p = &parsed.problem;
    let (n_t, n_x, n_y) = (p.n_t(), p.n_x(), p.n_y());
    let sx = rows(&v["sigmaX"]);
    let sv = rows(&v["sigmaV"]);
    let sc = rows(&v["sigmaC"]);
    let e_x = rel_err(&dense_state_covariance(&p.state_covariance, n_t, n_x), &sx);
    assert!(
        e_x <= 1e-12,
        "dense Σ_x rebuilt from the recognised model differs from sigmaX by {e_x:e} (relative)"
    );
    let e_v = rel_err(&dense_measurement_noise(&p.measurement_noise, n_t, n_y), &sv);
    assert!(e_v <= 1e-12, "Σ_v rebuild differs by {e_v:e}");
    let (mean, cov) = dense_prior(&p.prior, n_t, n_y * n_x);
    let e_c = rel_err(&cov, &sc);
    assert!(e_c <= 1e-12, "Σ_θ rebuild differs from sigmaC by {e_c:e}");
    let c: Vec<f64> = v["nominalVecC"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(mean, c, "prior mean must be nominalVecC");
    let x: Vec<f64> = v["nominalX"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let y: Vec<f64> = v["measuredY"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    for k in 0..n_t {
        for j in 0..n_x {
            assert_eq!(p.nominal_state[(k, j)], x[k * n_x + j]);
        }
        for i in 0..n_y {
            assert_eq!(p.measurements[(k, i)], y[k * n_y + i]);
        }
    }
    assert!(
        parsed
            .warnings
            .iter()
            .any(|w| w.contains("ignored fields") && w.contains("generator")),
        "extra fields must be reported: {:?}",
        parsed.warnings
    );
}

#[test]
fn synthetic_reference_problems_are_propagated_with_block_noise() {
    for name in ["synthetic_nT10.json", "synthetic_nT30.json"] {
        let Some(v) = load(name) else { return };
        let parsed = parse_problem(&v).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(
            parsed.structure,
            structure("reference", "propagated", "blocks", "random_walk"),
            "{name}"
        );
        let p = &parsed.problem;
        let n_t = v["nT"].as_u64().unwrap() as usize;
        assert_eq!((p.n_t(), p.n_x(), p.n_y()), (n_t, 3, 2));
        let StateCovariance::Propagated {
            transition,
            initial,
            process_noise,
        } = &p.state_covariance
        else {
            unreachable!()
        };
        // The generator's A, constant over time, recovered from Σ_{k+1,k} Σ_{k,k}⁻¹.
        let a_true = rows(&v["generator"]["params"]["matrixAk"]);
        let PerStep::Constant(a) = transition else {
            panic!("{name}: A_k should be recognised as constant")
        };
        assert!(rel_err(a, &a_true) < 1e-10, "{name}: A = {a:?}");
        // Σ_w = s·diag(covW) at every step including the first (README), so Σ_w = Σ_x0.
        let cov_w: Vec<f64> = v["generator"]["params"]["covW"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let s = v["sigmaX"][0][0].as_f64().unwrap() / cov_w[0];
        let q_true = diag(&cov_w.iter().map(|c| s * c).collect::<Vec<_>>());
        assert!(rel_err(initial, &q_true) < 1e-12, "{name}: Σ_x0");
        let PerStep::Constant(q) = process_noise else {
            panic!("{name}: Σ_w should be constant")
        };
        assert!(rel_err(q, &q_true) < 1e-9, "{name}: Σ_w = {q:?}");
        // Independent oracle: the lifted 𝒜 Σ_wx 𝒜ᵀ from the recognised parts equals sigmaX.
        let lifted = lifted_sigma_x(
            &per_step_list(transition, n_t - 1),
            initial,
            &per_step_list(process_noise, n_t - 1),
            n_t,
        );
        let e = rel_err(&lifted, &rows(&v["sigmaX"]));
        assert!(e <= 1e-12, "{name}: 𝒜 Σ_wx 𝒜ᵀ differs from sigmaX by {e:e}");
        let MeasurementNoise::Blocks(PerStep::Constant(sv)) = &p.measurement_noise else {
            panic!("{name}: Σ_v should be constant blocks")
        };
        assert_eq!(sv.nrows(), 2);
        let Prior::RandomWalk {
            step_cov: PerStep::Constant(_),
            ..
        } = &p.prior
        else {
            panic!("{name}: the prior should be a random walk with constant Σ_η")
        };
        check_rebuild(&v, &parsed);
        assert!(
            !parsed.warnings.iter().any(|w| w.contains("dense")),
            "{name}: no dense fallback expected: {:?}",
            parsed.warnings
        );
        println!("{name}: {:?}, dense Σ_x rebuild error {e:e}", parsed.structure);
    }
}

#[test]
fn depth_reference_problems_are_independent() {
    for name in [
        "depth_sigma0.1_nT10.json",
        "depth_sigma0.1_nT30.json",
        "depth_sigma0.5_nT10.json",
        "depth_sigma0.5_nT30.json",
    ] {
        let Some(v) = load(name) else { return };
        let parsed = parse_problem(&v).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(
            parsed.structure,
            structure("reference", "independent", "blocks", "random_walk"),
            "{name}"
        );
        let p = &parsed.problem;
        assert_eq!((p.n_x(), p.n_y()), (6, 1));
        let StateCovariance::Independent {
            blocks: PerStep::Varying(blocks),
        } = &p.state_covariance
        else {
            panic!("{name}: expected varying independent blocks (Σ_x0 = 0.01·I, then 5·I)")
        };
        assert_eq!(blocks.len(), p.n_t());
        assert!(rel_err(&blocks[0], &diag(&[0.01; 6])) < 1e-15);
        for b in &blocks[1..] {
            assert!(rel_err(b, &diag(&[5.0; 6])) < 1e-15);
        }
        let Prior::RandomWalk {
            initial_cov,
            step_cov: PerStep::Constant(eta),
            ..
        } = &p.prior
        else {
            panic!("{name}: expected a random walk with constant Σ_η")
        };
        assert!(rel_err(initial_cov, &eye(6)) < 1e-15 && rel_err(eta, &eye(6)) < 1e-15);
        check_rebuild(&v, &parsed);
    }
}

#[test]
fn perturbed_reference_matrices_fall_back_to_dense() {
    let Some(syn) = load("synthetic_nT10.json") else { return };
    let Some(depth) = load("depth_sigma0.1_nT10.json") else {
        return;
    };
    // sigmaX: perturb a non-adjacent block symmetrically (breaks the Markov structure).
    for (v, r, c) in [(&syn, 9, 0), (&depth, 12, 0)] {
        let mut v = v.clone();
        let bump = 1e-6 * rows(&v["sigmaX"]).get(0, 0).abs().max(1.0);
        for (i, j) in [(r, c), (c, r)] {
            let x = v["sigmaX"][i][j].as_f64().unwrap();
            v["sigmaX"][i][j] = json!(x + bump);
        }
        let parsed = parse_problem(&v).expect("perturbed problem is still valid");
        assert_eq!(parsed.structure.state_covariance, "dense");
        assert!(matches!(parsed.problem.state_covariance, StateCovariance::Dense(_)));
        assert!(
            parsed
                .warnings
                .iter()
                .any(|w| w.contains("sigmaX has no recognised structure")),
            "{:?}",
            parsed.warnings
        );
    }
    // An adjacent off-diagonal block on a block-diagonal sigmaX is still Markov: propagated.
    let mut v = depth.clone();
    for (i, j) in [(6, 0), (0, 6)] {
        v["sigmaX"][i][j] = json!(1e-3);
    }
    let parsed = parse_problem(&v).unwrap();
    assert_eq!(parsed.structure.state_covariance, "propagated");
    let e = rel_err(
        &dense_state_covariance(&parsed.problem.state_covariance, 10, 6),
        &rows(&v["sigmaX"]),
    );
    assert!(e <= 1e-12, "{e:e}");
    // sigmaV off the diagonal blocks → dense noise.
    let mut v = syn.clone();
    for (i, j) in [(0, 2), (2, 0)] {
        v["sigmaV"][i][j] = json!(1e-3);
    }
    let parsed = parse_problem(&v).unwrap();
    assert_eq!(parsed.structure.measurement_noise, "dense");
    assert!(matches!(parsed.problem.measurement_noise, MeasurementNoise::Dense(_)));
    // sigmaC: break cov(θ_i, θ_j) = Σ_{min,min} → dense prior.
    let mut v = depth.clone();
    for (i, j) in [(13, 0), (0, 13)] {
        let x = v["sigmaC"][i][j].as_f64().unwrap();
        v["sigmaC"][i][j] = json!(x + 1e-4);
    }
    let parsed = parse_problem(&v).unwrap();
    assert_eq!(parsed.structure.prior, "dense");
    assert!(matches!(parsed.problem.prior, Prior::Dense { .. }));
    assert!(
        parsed
            .warnings
            .iter()
            .any(|w| w.contains("sigmaC is not a random-walk"))
    );
    // A perturbation below the tolerance (1e-10 relative) keeps the structure.
    let mut v = depth.clone();
    for (i, j) in [(12, 0), (0, 12)] {
        v["sigmaX"][i][j] = json!(1e-12);
    }
    assert_eq!(parse_problem(&v).unwrap().structure.state_covariance, "independent");
}

#[test]
fn reference_covariance_override() {
    let Some(syn) = load("synthetic_nT10.json") else { return };
    let Some(depth) = load("depth_sigma0.1_nT10.json") else {
        return;
    };
    let e = with_covariance_model(&depth, CovarianceModel::Propagated).unwrap_err();
    assert_eq!(e.path, "sigmaX");
    let same = with_covariance_model(&depth, CovarianceModel::Independent).unwrap();
    assert_eq!(same.structure.state_covariance, "independent");
    let p = with_covariance_model(&syn, CovarianceModel::Independent).unwrap();
    assert_eq!(p.structure.state_covariance, "independent");
    assert!(p.warnings.iter().any(|w| w.contains("overridden")));
    let StateCovariance::Independent { blocks } = &p.problem.state_covariance else {
        unreachable!()
    };
    let sx = rows(&syn["sigmaX"]);
    let s00 = Mat::from_fn(3, 3, |i, j| sx[(i, j)]);
    assert!(rel_err(blocks.at(0), &s00) < 1e-15);
    assert!(
        rel_err(blocks.at(5), &s00) < 1e-9,
        "Σ_w = Σ_x0 in the synthetic example"
    );
}

// ------------------------------------------------------------------------------------------
// Structured form
// ------------------------------------------------------------------------------------------

#[test]
fn structured_form_builds_the_problem() {
    let n_t = 6;
    let parsed = parse_problem(&base_structured(n_t)).unwrap();
    assert_eq!(
        parsed.structure,
        structure("structured", "propagated", "blocks", "random_walk")
    );
    assert!(parsed.warnings.is_empty(), "{:?}", parsed.warnings);
    assert_eq!(parsed.time.as_deref(), Some(&[0.0, 0.5, 1.0, 1.5, 2.0, 2.5][..]));
    let p = &parsed.problem;
    assert_eq!((p.n_t(), p.n_x(), p.n_y(), p.n_theta()), (n_t, 2, 2, 4));
    assert!(p.estimate_bias);
    assert_eq!(
        p.sdp_scaling,
        SdpScaling {
            desired_snr: 20.0,
            matrix_scale: None
        }
    );
    // x̄_{k+1} = A x̄_k + B u_k by hand.
    let mut x = [0.0, 1.0];
    for k in 0..n_t {
        assert_eq!([p.nominal_state[(k, 0)], p.nominal_state[(k, 1)]], x, "x̄ at step {k}");
        let u = 0.1 * (k % 3) as f64;
        x = [x[0] + 0.5 * x[1] + 0.125 * u, x[1] + 0.5 * u];
    }
    assert!(p.measurements[(1, 1)].is_nan() && p.measurements[(1, 0)].is_finite());
    assert_eq!(p.n_observed(), 2 * n_t - 1);
    let StateCovariance::Propagated {
        transition,
        initial,
        process_noise,
    } = &p.state_covariance
    else {
        unreachable!()
    };
    assert_eq!(
        transition,
        &PerStep::Constant(Mat::from_fn(2, 2, |i, j| [[1.0, 0.5], [0.0, 1.0]][i][j]))
    );
    assert_eq!(initial, &diag(&[0.01, 0.02]));
    assert_eq!(process_noise, &PerStep::Constant(diag(&[0.001, 0.001])));
    assert_eq!(
        p.measurement_noise,
        MeasurementNoise::Blocks(PerStep::Constant(Mat::from_fn(2, 2, |i, j| [
            [0.01, 0.002],
            [0.002, 0.02]
        ][i][j])))
    );
    let Prior::RandomWalk {
        mean,
        initial_cov,
        step_cov,
    } = &p.prior
    else {
        unreachable!()
    };
    assert_eq!(mean[(3, 1)], 0.03);
    assert_eq!(mean[(3, 0)], 1.0);
    assert_eq!(initial_cov, &eye(4));
    assert_eq!(step_cov, &PerStep::Constant(diag(&[0.1; 4])));
}

#[test]
fn structured_covariance_model_switch() {
    let v = base_structured(5);
    let ind = with_covariance_model(&v, CovarianceModel::Independent).unwrap();
    assert_eq!(ind.structure.state_covariance, "independent");
    assert!(ind.warnings.iter().any(|w| w.contains("overridden")));
    let StateCovariance::Independent {
        blocks: PerStep::Varying(b),
    } = &ind.problem.state_covariance
    else {
        unreachable!()
    };
    assert_eq!(b.len(), 5);
    assert_eq!(b[0], diag(&[0.01, 0.02]));
    assert_eq!(b[4], diag(&[0.001, 0.001]));
    // An independent file can be propagated when it has system.A ...
    let mut vi = v.clone();
    vi["state_noise"]["model"] = json!("independent");
    let prop = parse_problem_with(&vi, Some(CovarianceModel::Propagated)).unwrap();
    assert_eq!(prop.structure.state_covariance, "propagated");
    assert_eq!(
        prop.problem.state_covariance,
        parse_problem(&v).unwrap().problem.state_covariance
    );
    // ... not without it.
    let mut no_a = vi.clone();
    let ns = parse_problem(&v).unwrap().problem.nominal_state;
    let obj = no_a.as_object_mut().unwrap();
    for k in ["system", "inputs", "initial_state"] {
        obj.remove(k);
    }
    obj.insert("nominal_state".into(), format::mat_to_json(&ns));
    assert_eq!(parse_problem(&no_a).unwrap().structure.state_covariance, "independent");
    let e = with_covariance_model(&no_a, CovarianceModel::Propagated).unwrap_err();
    assert_eq!(e.path, "system.A");
    // Explicit blocks cannot be propagated.
    let mut blocks = no_a.clone();
    blocks["state_noise"] = json!({ "model": "independent", "blocks": 0.5 });
    assert_eq!(
        parse_problem(&blocks).unwrap().structure.state_covariance,
        "independent"
    );
    assert_eq!(
        with_covariance_model(&blocks, CovarianceModel::Propagated)
            .unwrap_err()
            .path,
        "state_noise.blocks"
    );
    assert_eq!(
        "propagated".parse::<CovarianceModel>().unwrap(),
        CovarianceModel::Propagated
    );
    assert!("markov".parse::<CovarianceModel>().is_err());
}

#[test]
fn shorthands_and_per_step_lists() {
    let n_t = 4;
    let mut v = base_structured(n_t);
    v["measurement_noise"] = json!([0.01, { "diagonal": [0.02, 0.03] }, [[0.04, 0.0], [0.0, 0.05]], 0.06]);
    v["state_noise"]["process_noise"] = json!([[[0.1, 0.0], [0.0, 0.1]], 0.2, { "diagonal": [0.3, 0.4] }]);
    v["system"]["A"] = json!([1.0, [[1.0, 0.1], [0.0, 1.0]], { "diagonal": [0.5, 0.5] }]);
    v["sdp"]["matrix_scale"] = json!(2.0);
    let p = parse_problem(&v).unwrap().problem;
    let MeasurementNoise::Blocks(PerStep::Varying(mn)) = &p.measurement_noise else {
        unreachable!()
    };
    assert_eq!(mn[0], diag(&[0.01, 0.01]));
    assert_eq!(mn[1], diag(&[0.02, 0.03]));
    assert_eq!(mn[3], diag(&[0.06, 0.06]));
    let StateCovariance::Propagated {
        transition: PerStep::Varying(a),
        process_noise: PerStep::Varying(q),
        ..
    } = &p.state_covariance
    else {
        unreachable!()
    };
    assert_eq!((a.len(), q.len()), (3, 3));
    assert_eq!(a[0], eye(2));
    assert_eq!(a[2], diag(&[0.5, 0.5]));
    assert_eq!(q[2], diag(&[0.3, 0.4]));
    let m = p.sdp_scaling.matrix_scale.as_ref().unwrap();
    assert_eq!(m, &diag(&[2.0; 8]));
    // The nominal state used the per-step A: x̄_2 = A_1 x̄_1 + B u_1.
    let x1 = [p.nominal_state[(1, 0)], p.nominal_state[(1, 1)]];
    assert_eq!(p.nominal_state[(2, 0)], x1[0] + 0.1 * x1[1] + 0.125 * 0.1);
    // Dense prior from initial_mean + drift.
    let mut d = base_structured(3);
    d["prior"] =
        json!({ "kind": "dense", "initial_mean": [1.0, 0.0, 0.0, 1.0], "drift": [0.5, 0.0, 0.0, 0.0], "cov": 2.0 });
    let p = parse_problem(&d).unwrap();
    assert_eq!(p.structure.prior, "dense");
    let Prior::Dense { mean, cov } = &p.problem.prior else {
        unreachable!()
    };
    assert_eq!(mean[8], 2.0);
    assert_eq!(cov, &diag(&[2.0; 12]));
}

#[test]
fn structured_round_trip_is_exact() {
    for (seed, n_t, n_x, n_y) in [(1u64, 5, 3, 2), (2, 8, 2, 1), (3, 3, 1, 3)] {
        let p = random_propagated(seed, n_t, n_x, n_y);
        let text = serde_json::to_string(&problem_to_structured_json(&p).unwrap()).unwrap();
        let back = parse_problem_str(&text, None).unwrap();
        assert_eq!(
            back.structure,
            structure("structured", "propagated", "blocks", "random_walk")
        );
        // NaN != NaN: compare the measurements' missing pattern separately.
        assert_eq!(back.problem.n_observed(), p.n_observed());
        let mut a = back.problem.clone();
        let mut b = p.clone();
        a.measurements = Mat::from_fn(n_t, n_y, |k, i| {
            if a.measurements[(k, i)].is_nan() {
                9e9
            } else {
                a.measurements[(k, i)]
            }
        });
        b.measurements = Mat::from_fn(n_t, n_y, |k, i| {
            if b.measurements[(k, i)].is_nan() {
                9e9
            } else {
                b.measurements[(k, i)]
            }
        });
        assert_eq!(a, b, "seed {seed}");
    }
    // Independent model and dense prior round trip too.
    let mut p = parse_problem(&base_structured(4)).unwrap().problem;
    p.state_covariance = StateCovariance::Independent {
        blocks: PerStep::Varying((0..4).map(|k| diag(&[1.0 + k as f64, 2.0])).collect()),
    };
    let (mean, cov) = dense_prior(&p.prior, 4, 4);
    p.prior = Prior::Dense { mean, cov };
    p.sdp_scaling.matrix_scale = Some(Mat::from_fn(8, 8, |i, j| (i * 8 + j) as f64 * 0.01));
    let back = parse_problem(&problem_to_structured_json(&p).unwrap()).unwrap();
    assert_eq!(
        back.structure,
        structure("structured", "independent", "blocks", "dense")
    );
    assert_eq!(back.problem.prior, p.prior);
    assert_eq!(back.problem.state_covariance, p.state_covariance);
    assert_eq!(back.problem.sdp_scaling, p.sdp_scaling);
    // A dense Σ_x has no structured form.
    p.state_covariance = StateCovariance::Dense(eye(8));
    assert_eq!(problem_to_structured_json(&p).unwrap_err().path, "state_noise");
}

#[test]
fn reference_round_trip_recognises_time_varying_structure() {
    for (seed, n_t, n_x, n_y) in [(11u64, 6, 3, 2), (12, 12, 2, 1)] {
        let p = random_propagated(seed, n_t, n_x, n_y);
        let v = problem_to_reference_json(&p);
        let back = parse_problem(&v).unwrap();
        assert_eq!(
            back.structure,
            structure("reference", "propagated", "blocks", "random_walk"),
            "seed {seed}"
        );
        assert!(back.warnings.is_empty(), "{:?}", back.warnings);
        let q = &back.problem;
        let (
            StateCovariance::Propagated {
                transition: ta,
                initial: ia,
                process_noise: qa,
            },
            StateCovariance::Propagated {
                transition: tb,
                initial: ib,
                process_noise: qb,
            },
        ) = (&q.state_covariance, &p.state_covariance)
        else {
            unreachable!()
        };
        assert!(matches!(ta, PerStep::Varying(_)), "time-varying A_k must stay varying");
        for k in 0..n_t - 1 {
            assert!(
                rel_err(ta.at(k), tb.at(k)) < 1e-9,
                "A_{k}: {:e}",
                rel_err(ta.at(k), tb.at(k))
            );
            assert!(rel_err(qa.at(k), qb.at(k)) < 1e-9, "Σ_w,{k}");
        }
        assert!(rel_err(ia, ib) < 1e-15);
        assert_eq!(q.measurement_noise, p.measurement_noise);
        let (
            Prior::RandomWalk {
                mean: ma,
                initial_cov: ca,
                step_cov: sa,
            },
            Prior::RandomWalk {
                mean: mb,
                initial_cov: cb,
                step_cov: sb,
            },
        ) = (&q.prior, &p.prior)
        else {
            unreachable!()
        };
        assert_eq!(ma, mb);
        assert_eq!(ca, cb);
        for k in 0..n_t - 1 {
            assert!(rel_err(sa.at(k), sb.at(k)) < 1e-12);
        }
        assert_eq!(q.estimate_bias, p.estimate_bias);
        assert_eq!(q.sdp_scaling, p.sdp_scaling);
        // The rebuild from the recognised parts matches the lifted oracle.
        let e = rel_err(
            &dense_state_covariance(&q.state_covariance, n_t, n_x),
            &lifted_sigma_x(&per_step_list(tb, n_t - 1), ib, &per_step_list(qb, n_t - 1), n_t),
        );
        assert!(e < 1e-12, "{e:e}");
    }
}

// ------------------------------------------------------------------------------------------
// Errors name their path
// ------------------------------------------------------------------------------------------

#[test]
fn structured_errors_name_their_path() {
    type Edit = Box<dyn Fn(&mut Value)>;
    let n_t = 20;
    let cases: Vec<(&str, Edit)> = vec![
        (
            "measurements[17][0]",
            Box::new(|v| v["measurements"][17][0] = json!("abc")),
        ),
        ("measurements[3]", Box::new(|v| v["measurements"][3] = json!([1.0]))),
        (
            "measurements",
            Box::new(|v| v["measurements"] = json!((0..20).map(|_| json!([null, null])).collect::<Vec<_>>())),
        ),
        ("foo", Box::new(|v| v["foo"] = json!(1))),
        ("prior.bogus", Box::new(|v| v["prior"]["bogus"] = json!(1))),
        (
            "prior",
            Box::new(|v| {
                v.as_object_mut().unwrap().remove("prior");
            }),
        ),
        (
            "prior.kind",
            Box::new(|v| {
                v["prior"].as_object_mut().unwrap().remove("kind");
            }),
        ),
        (
            "prior.initial_cov[2][1]",
            Box::new(|v| v["prior"]["initial_cov"][2][1] = json!("x")),
        ),
        (
            "prior.initial_cov[1][2]",
            Box::new(|v| v["prior"]["initial_cov"][2][1] = json!(0.5)),
        ),
        (
            "prior.initial_cov[3]",
            Box::new(|v| v["prior"]["initial_cov"][3] = json!([0.0, 1.0])),
        ),
        (
            "prior.initial_cov.diagonal[2]",
            Box::new(|v| v["prior"]["initial_cov"] = json!({ "diagonal": [1.0, 1.0, -1.0, 1.0] })),
        ),
        (
            "prior.initial_cov.scale",
            Box::new(|v| v["prior"]["initial_cov"] = json!({ "diagonal": [1.0, 1.0, 1.0, 1.0], "scale": 2 })),
        ),
        ("prior.kind", Box::new(|v| v["prior"]["kind"] = json!("gaussian"))),
        (
            "prior.initial_mean",
            Box::new(|v| v["prior"]["initial_mean"] = json!([1.0, 2.0])),
        ),
        (
            "prior.initial_mean",
            Box::new(|v| {
                v["prior"]["initial_mean"] = json!([1e308, 0.0, 0.0, 0.0]);
                v["prior"]["drift"] = json!([1e308, 0.0, 0.0, 0.0]);
            }),
        ),
        (
            "prior.step_cov",
            Box::new(|v| v["prior"]["step_cov"] = json!([0.1, 0.1])),
        ),
        ("prior.cov", Box::new(|v| v["prior"]["cov"] = json!(1.0))),
        (
            "measurement_noise[4]",
            Box::new(|v| {
                let mut l: Vec<Value> = (0..20).map(|_| json!([[0.01, 0.0], [0.0, 0.01]])).collect();
                l[4] = json!([[1.0, 2.0], [2.0, 1.0]]);
                v["measurement_noise"] = json!(l);
            }),
        ),
        (
            "measurement_noise[1]",
            Box::new(|v| v["measurement_noise"] = json!([[0.01, 0.0], [0.0]])),
        ),
        ("measurement_noise", Box::new(|v| v["measurement_noise"] = json!("big"))),
        ("measurement_noise", Box::new(|v| v["measurement_noise"] = json!(-0.01))),
        (
            "state_noise.initial",
            Box::new(|v| v["state_noise"]["initial"] = json!(-1.0)),
        ),
        (
            "state_noise.initial.diagonal",
            Box::new(|v| v["state_noise"]["initial"] = json!({ "diagonal": [0.01] })),
        ),
        (
            "state_noise.initial.diagonal[1]",
            Box::new(|v| v["state_noise"]["initial"] = json!({ "diagonal": [0.01, -1.0] })),
        ),
        (
            "state_noise.initial.diagonal[0]",
            Box::new(|v| v["state_noise"]["initial"] = json!({ "diagonal": [true, 1.0] })),
        ),
        (
            "state_noise.model",
            Box::new(|v| v["state_noise"]["model"] = json!("markov")),
        ),
        (
            "state_noise.process_noise",
            Box::new(|v| v["state_noise"]["process_noise"] = json!([0.1, 0.2, 0.3])),
        ),
        (
            "state_noise.process_noise",
            Box::new(|v| {
                v["state_noise"].as_object_mut().unwrap().remove("process_noise");
            }),
        ),
        (
            "state_noise.process_noise[2]",
            Box::new(|v| {
                let mut l: Vec<Value> = (0..19).map(|_| json!(0.1)).collect();
                l[2] = json!([[0.1, 0.2], [0.2, 0.1]]);
                v["state_noise"]["process_noise"] = json!(l);
            }),
        ),
        ("system.A", Box::new(|v| v["system"]["A"] = json!([[1.0]]))),
        (
            "system.A[2]",
            Box::new(|v| {
                let mut l: Vec<Value> = (0..19).map(|_| json!([[1.0, 0.0], [0.0, 1.0]])).collect();
                l[2] = json!([[1.0, 0.0, 0.0]]);
                v["system"]["A"] = json!(l);
            }),
        ),
        (
            "system.B[0]",
            Box::new(|v| v["system"]["B"] = json!([[1.0, 2.0], [3.0, 4.0]])),
        ),
        ("system.B", Box::new(|v| v["system"]["B"] = json!([[1.0]]))),
        (
            "system.B",
            Box::new(|v| {
                v["system"].as_object_mut().unwrap().remove("B");
            }),
        ),
        ("system.dt", Box::new(|v| v["system"]["dt"] = json!(-0.5))),
        ("system.C", Box::new(|v| v["system"]["C"] = json!(1))),
        (
            "inputs",
            Box::new(|v| {
                v["inputs"].as_array_mut().unwrap().pop();
            }),
        ),
        ("inputs[4]", Box::new(|v| v["inputs"][4] = json!([1.0, 2.0]))),
        ("inputs[4][0]", Box::new(|v| v["inputs"][4][0] = json!(null))),
        (
            "inputs",
            Box::new(|v| v["nominal_state"] = json!((0..20).map(|_| json!([0.0, 0.0])).collect::<Vec<_>>())),
        ),
        (
            "nominal_state",
            Box::new(|v| {
                let o = v.as_object_mut().unwrap();
                for k in ["system", "inputs", "initial_state"] {
                    o.remove(k);
                }
            }),
        ),
        ("time", Box::new(|v| v["time"] = json!([0.0, 1.0]))),
        ("estimate_bias", Box::new(|v| v["estimate_bias"] = json!("yes"))),
        ("sdp.desired_snr", Box::new(|v| v["sdp"]["desired_snr"] = json!("x"))),
        (
            "sdp.matrix_scale",
            Box::new(|v| v["sdp"]["matrix_scale"] = json!([[1.0]])),
        ),
        ("sdp.tolerance", Box::new(|v| v["sdp"]["tolerance"] = json!(1e-8))),
    ];
    for (expected, edit) in &cases {
        let mut v = base_structured(n_t);
        edit(&mut v);
        let e = expect_err(&v);
        assert_eq!(&e.path, expected, "wrong path; reason: {}", e.reason);
        println!("{e}");
        assert!(!e.reason.is_empty());
        assert!(e.to_string().starts_with(expected));
    }
    // The unedited problem is fine (so every error above comes from its edit).
    parse_problem(&base_structured(n_t)).unwrap();
    assert_eq!(expect_err(&json!([1, 2])).path, ".");
    assert_eq!(expect_err(&json!({})).path, "measurements");
    let e = parse_problem_str("{\"measurements\": [[NaN]]}", None).unwrap_err();
    assert_eq!(e.path, ".");
    assert!(e.reason.contains("null"), "{}", e.reason);
}

#[test]
fn reference_errors_name_their_path() {
    type Edit = Box<dyn Fn(&mut Value)>;
    let base = problem_to_reference_json(&parse_problem(&base_structured(5)).unwrap().problem);
    let cases: Vec<(&str, Edit)> = vec![
        (
            "measuredY",
            Box::new(|v| {
                v["measuredY"].as_array_mut().unwrap().pop();
            }),
        ),
        ("measuredY[3]", Box::new(|v| v["measuredY"][3] = json!("x"))),
        (
            "sigmaX[5]",
            Box::new(|v| {
                v["sigmaX"][5].as_array_mut().unwrap().pop();
            }),
        ),
        ("sigmaX[2][3]", Box::new(|v| v["sigmaX"][2][3] = json!("s"))),
        (
            "sigmaX",
            Box::new(|v| {
                v["sigmaX"].as_array_mut().unwrap().pop();
            }),
        ),
        (
            "sigmaX[0][1]",
            Box::new(|v| {
                let x = v["sigmaX"][0][1].as_f64().unwrap();
                v["sigmaX"][0][1] = json!(x + 1e-3);
            }),
        ),
        (
            "sigmaC",
            Box::new(|v| {
                v.as_object_mut().unwrap().remove("sigmaC");
            }),
        ),
        ("sizeCk[0]", Box::new(|v| v["sizeCk"] = json!([0, 2]))),
        ("sizeCk", Box::new(|v| v["sizeCk"] = json!([2]))),
        ("sigmaV", Box::new(|v| v["sigmaV"][6][6] = json!(-1.0))),
        (
            "nominalVecC",
            Box::new(|v| {
                v["nominalVecC"].as_array_mut().unwrap().push(json!(1.0));
            }),
        ),
        ("nominalX", Box::new(|v| v["nominalX"] = json!(3))),
        ("estimateBias", Box::new(|v| v["estimateBias"] = json!("x"))),
        ("desiredSnr", Box::new(|v| v["desiredSnr"] = json!([1]))),
        ("matrixScale", Box::new(|v| v["matrixScale"] = json!([[1.0]]))),
        (
            "sigmaC",
            Box::new(|v| {
                // Not positive definite: a negative increment makes the dense Σ_θ indefinite.
                for i in 0..4 {
                    v["sigmaC"][16 + i][16 + i] = json!(-5.0);
                }
            }),
        ),
    ];
    for (expected, edit) in &cases {
        let mut v = base.clone();
        edit(&mut v);
        let e = expect_err(&v);
        assert_eq!(&e.path, expected, "wrong path; reason: {}", e.reason);
        println!("{e}");
    }
    let mut v = base.clone();
    v["sigmaV"][6][6] = json!(-1.0);
    assert!(expect_err(&v).reason.contains("block 3"), "{}", expect_err(&v).reason);
    // The unedited reference problem parses, with its structure recognised, and no warnings.
    let p = parse_problem(&base).unwrap();
    assert_eq!(
        p.structure,
        structure("reference", "propagated", "blocks", "random_walk")
    );
    assert!(p.warnings.is_empty());
    // Extra fields are warnings; the MATLAB layout of vectors as columns is accepted.
    let mut v = base.clone();
    v["comment"] = json!("hello");
    v["measuredY"] = json!(
        v["measuredY"]
            .as_array()
            .unwrap()
            .iter()
            .map(|y| json!([y]))
            .collect::<Vec<_>>()
    );
    v["estimateBias"] = json!(1);
    let q = parse_problem(&v).unwrap();
    assert_eq!(q.warnings.len(), 1);
    assert!(q.warnings[0].contains("comment"));
    assert_eq!(q.problem.n_observed(), p.problem.n_observed());
}

// ------------------------------------------------------------------------------------------
// Documentation examples
// ------------------------------------------------------------------------------------------

#[test]
fn documented_examples_parse() {
    let doc_path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../docs/problem-format.md");
    let doc = std::fs::read_to_string(&doc_path).unwrap_or_else(|e| panic!("{}: {e}", doc_path.display()));
    let mut blocks = Vec::new();
    let mut current: Option<String> = None;
    for line in doc.lines() {
        match &mut current {
            None if line.trim_start() == "```json" => current = Some(String::new()),
            Some(text) if line.trim_start().starts_with("```") => {
                blocks.push(std::mem::take(text));
                current = None;
            }
            Some(text) => {
                text.push_str(line);
                text.push('\n');
            }
            None => {}
        }
    }
    assert!(current.is_none(), "unterminated ```json block");
    let mut problems = 0;
    let mut forms = std::collections::BTreeSet::new();
    for (i, b) in blocks.iter().enumerate() {
        let v: Value =
            serde_json::from_str(b).unwrap_or_else(|e| panic!("```json block {i} is not valid JSON: {e}\n{b}"));
        if v.get("measurements").is_some() || v.get("sigmaV").is_some() {
            let p = parse_problem(&v).unwrap_or_else(|e| panic!("documented example {i} does not parse: {e}\n{b}"));
            forms.insert(format!("{}/{}", p.structure.form, p.structure.state_covariance));
            problems += 1;
        }
    }
    assert!(
        problems >= 3,
        "expected at least 3 complete examples in the doc, found {problems}"
    );
    assert!(
        forms.contains("structured/independent") && forms.contains("structured/propagated"),
        "{forms:?}"
    );
    assert!(forms.iter().any(|f| f.starts_with("reference/")), "{forms:?}");
}

// ------------------------------------------------------------------------------------------
// Output
// ------------------------------------------------------------------------------------------

fn estimate(rows: Vec<usize>, n_t: usize, n_x: usize, offset: f64, stop: StopReason, status: &str) -> Estimate {
    let n_y = rows.len();
    Estimate {
        rows,
        theta: Mat::from_fn(n_t, n_y * n_x, |k, a| offset + k as f64 + 0.1 * a as f64),
        bias: vec![offset; n_y],
        predicted: Mat::from_fn(n_t, n_y, |k, _| offset + k as f64),
        smoothed: Mat::from_fn(n_t, n_y, |k, _| offset - k as f64),
        predicted_std: None,
        smoothed_std: None,
        theta_std: Some(Mat::from_fn(n_t, n_y * n_x, |_, a| offset + a as f64)),
        posterior_note: None,
        cost_warm_start: 10.0 + offset,
        cost: 5.0 + offset,
        cost_terms: CostTerms {
            logdet: 1.0,
            residual: 2.0 + offset,
            prior: 2.0,
        },
        warm_start: "sdp_batched(10)".into(),
        sdp: Some(SdpReport {
            status: status.into(),
            objective: 3.0,
            iterations: 20,
            batch_size: Some(10),
            batches: 2,
            solve_time_s: 0.1,
        }),
        evaluator: Evaluator::Propagated,
        iterations: 7,
        stop_reason: stop,
        gradient_norm: 1e-9 * (1.0 + offset),
        timings: Timings {
            warm_start_s: 0.1,
            gd_s: 0.2,
            posterior_s: 0.3,
            total_s: 0.6,
        },
        noise_scale: None,
        starts: Vec::new(),
    }
}

#[test]
fn solution_json_shapes_and_totals() {
    let parsed = parse_problem(&base_structured(4)).unwrap();
    let p = &parsed.problem;
    let (n_t, n_x, n_y) = (4, 2, 2);
    let parts = vec![
        estimate(vec![0], n_t, n_x, 0.0, StopReason::GradientTolerance, "Solved"),
        estimate(vec![1], n_t, n_x, 1.0, StopReason::MaxIterations, "AlmostSolved"),
    ];
    let theta = Mat::from_fn(n_t, n_y * n_x, |k, a| {
        let (row, j) = (a / n_x, a % n_x);
        parts[row].theta[(k, j)]
    });
    let solution = Solution {
        theta,
        bias: vec![0.0, 1.0],
        predicted: Mat::from_fn(n_t, n_y, |k, i| parts[i].predicted[(k, 0)]),
        smoothed: Mat::from_fn(n_t, n_y, |k, i| parts[i].smoothed[(k, 0)]),
        predicted_std: None,
        smoothed_std: None,
        cost: parts.iter().map(|e| e.cost).sum(),
        cost_warm_start: parts.iter().map(|e| e.cost_warm_start).sum(),
        timings: Timings {
            warm_start_s: 0.2,
            gd_s: 0.4,
            posterior_s: 0.6,
            total_s: 0.7,
        },
        parts,
    };
    let warnings = vec!["a warning".to_string()];
    let j = solution_to_json(&solution, p, &parsed.structure, &warnings);
    let theta = j["theta"].as_array().unwrap();
    assert_eq!(theta.len(), n_t);
    assert!(theta.iter().all(|r| r.as_array().unwrap().len() == n_y * n_x));
    let maps = j["output_maps"].as_array().unwrap();
    assert_eq!(maps.len(), n_t);
    for k in 0..n_t {
        for i in 0..n_y {
            for jx in 0..n_x {
                assert_eq!(maps[k][i][jx], theta[k][i * n_x + jx], "output_maps[{k}][{i}][{jx}]");
            }
        }
    }
    assert_eq!(j["theta"][2][3].as_f64().unwrap(), solution.theta[(2, 3)]);
    assert_eq!(j["predicted"].as_array().unwrap().len(), n_t);
    assert_eq!(j["smoothed"][3][1].as_f64().unwrap(), 1.0 - 3.0);
    assert!(j["predicted_std"].is_null() && j["smoothed_std"].is_null());
    assert_eq!(
        j["theta_std"][0][3].as_f64().unwrap(),
        2.0,
        "row 1's θ std, second state"
    );
    assert_eq!(j["bias"], json!([0.0, 1.0]));
    assert_eq!(j["cost"].as_f64().unwrap(), 11.0);
    assert_eq!(j["cost_warm_start"].as_f64().unwrap(), 21.0);
    assert_eq!(j["cost_terms"], json!({ "logdet": 2.0, "residual": 5.0, "prior": 4.0 }));
    assert_eq!(j["sdp"]["status"], "AlmostSolved");
    assert_eq!(j["sdp"]["iterations"], 40);
    assert_eq!(j["sdp"]["batches"], 4);
    assert_eq!(j["sdp"]["batch_size"], 10);
    assert_eq!(j["sdp"]["objective"].as_f64().unwrap(), 6.0);
    assert_eq!(j["iterations"], 14);
    assert_eq!(j["stop_reason"], "max_iterations");
    assert_eq!(
        j["timings_s"],
        json!({ "warm_start": 0.2, "gd": 0.4, "posterior": 0.6, "total": 0.7 })
    );
    assert_eq!(j["evaluator"], "propagated");
    assert_eq!(j["warm_start"], "sdp_batched(10)");
    assert_eq!(j["structure"]["state_covariance"], "propagated");
    assert_eq!(j["structure"]["form"], "structured");
    assert_eq!(j["warnings"], json!(["a warning"]));
    assert_eq!(j["dimensions"], json!({ "n_t": 4, "n_x": 2, "n_y": 2, "n_theta": 4 }));
    let parts = j["parts"].as_array().unwrap();
    assert_eq!(parts.len(), 2);
    assert_eq!(parts[1]["rows"], json!([1]));
    assert_eq!(parts[1]["stop_reason"], "max_iterations");
    assert_eq!(parts[0]["theta"].as_array().unwrap()[0].as_array().unwrap().len(), n_x);
    // Mixed evaluators are said so; no SDP gives null; non-finite numbers become null.
    let mut s2 = solution.clone();
    s2.parts[1].evaluator = Evaluator::Dense;
    for e in &mut s2.parts {
        e.sdp = None;
    }
    s2.cost = f64::INFINITY;
    let j2 = solution_to_json(&s2, p, &parsed.structure, &[]);
    assert_eq!(j2["evaluator"], "mixed");
    assert!(j2["sdp"].is_null());
    assert!(j2["cost"].is_null());
    // Serialises to text.
    assert!(serde_json::to_string(&j).unwrap().contains("\"output_maps\""));
}

// ------------------------------------------------------------------------------------------
// No panic on any input
// ------------------------------------------------------------------------------------------

const KEYS: &[&str] = &[
    "measurements",
    "time",
    "nominal_state",
    "system",
    "A",
    "B",
    "dt",
    "inputs",
    "initial_state",
    "state_noise",
    "model",
    "initial",
    "process_noise",
    "blocks",
    "measurement_noise",
    "prior",
    "kind",
    "initial_mean",
    "mean",
    "drift",
    "initial_cov",
    "step_cov",
    "cov",
    "estimate_bias",
    "sdp",
    "desired_snr",
    "matrix_scale",
    "diagonal",
    "sigmaV",
    "sigmaX",
    "sigmaC",
    "nominalX",
    "measuredY",
    "nominalVecC",
    "sizeCk",
    "estimateBias",
    "desiredSnr",
    "matrixScale",
    "random_walk",
    "dense",
    "independent",
    "propagated",
];

fn arb_json() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        (-3i64..5).prop_map(|i| json!(i)),
        prop::num::f64::NORMAL.prop_map(|x| json!(x)),
        prop::num::f64::ZERO.prop_map(|x| json!(x)),
        prop::sample::select(KEYS).prop_map(|s| json!(s)),
    ];
    leaf.prop_recursive(4, 48, 6, |inner| {
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
            prop::collection::btree_map(prop::sample::select(KEYS).prop_map(String::from), inner, 0..6)
                .prop_map(|m| Value::Object(m.into_iter().collect())),
        ]
    })
}

/// Replace (or, for `None`, delete) the node reached by following `steps` from the root.
fn mutate(node: &mut Value, steps: &[usize], replacement: Option<Value>) {
    let Some((&s, rest)) = steps.split_first() else {
        if let Some(r) = replacement {
            *node = r;
        }
        return;
    };
    match node {
        Value::Array(a) if !a.is_empty() => {
            let i = s % a.len();
            if rest.is_empty() && replacement.is_none() {
                a.remove(i);
            } else {
                mutate(&mut a[i], rest, replacement);
            }
        }
        Value::Object(o) if !o.is_empty() => {
            let k = o.keys().nth(s % o.len()).unwrap().clone();
            if rest.is_empty() && replacement.is_none() {
                o.remove(&k);
            } else {
                mutate(o.get_mut(&k).unwrap(), rest, replacement);
            }
        }
        _ => {
            if let Some(r) = replacement {
                *node = r;
            }
        }
    }
}

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 384,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x5d9_9d00),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn random_json_never_panics(v in arb_json()) {
        let _ = parse_problem(&v);
        let _ = with_covariance_model(&v, CovarianceModel::Propagated);
        let _ = with_covariance_model(&v, CovarianceModel::Independent);
    }

    #[test]
    fn mutated_valid_files_never_panic(
        which in 0usize..2,
        steps in prop::collection::vec(any::<usize>(), 1..5),
        replacement in prop::option::weighted(0.8, arb_json()),
        model in prop::option::of(prop_oneof![Just(CovarianceModel::Independent), Just(CovarianceModel::Propagated)]),
    ) {
        let base = base_structured(4);
        let mut v = if which == 0 {
            base
        } else {
            problem_to_reference_json(&parse_problem(&base).unwrap().problem)
        };
        mutate(&mut v, &steps, replacement);
        match parse_problem_with(&v, model) {
            Ok(p) => prop_assert!(p.problem.validate().is_ok()),
            Err(e) => prop_assert!(!e.path.is_empty() && !e.reason.is_empty()),
        }
    }

    #[test]
    fn arbitrary_text_never_panics(s in "\\PC{0,80}") {
        let _ = parse_problem_str(&s, None);
    }
}

// ------------------------------------------------------------------------------------------
// The parsed reference problems give the independent port's J (layout and structure end to end)
// ------------------------------------------------------------------------------------------

/// The same problem with the dense matrices as given (no structure recognition).
fn dense_problem(v: &Value, p: &Problem) -> Problem {
    let c: Vec<f64> = v["nominalVecC"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    Problem::new(
        p.nominal_state.clone(),
        p.measurements.clone(),
        MeasurementNoise::Dense(rows(&v["sigmaV"])),
        StateCovariance::Dense(rows(&v["sigmaX"])),
        Prior::Dense {
            mean: c,
            cov: rows(&v["sigmaC"]),
        },
        p.estimate_bias,
        p.sdp_scaling.clone(),
    )
    .unwrap()
}

#[test]
fn parsed_reference_problems_reproduce_the_ports_costs() {
    let Some(dir) = reference_dir() else { return };
    let results: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap();
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1.0);
    for (name, runs) in results.as_object().unwrap() {
        let v = load(&format!("{name}.json")).unwrap();
        let parsed = parse_problem(&v).unwrap();
        let structured = estimator::cost::CostModel::new(&parsed.problem).unwrap();
        let dense_p = dense_problem(&v, &parsed.problem);
        let dense = estimator::cost::CostModel::new(&dense_p).unwrap();
        assert_eq!(dense.evaluator(), Evaluator::Dense);
        let expected_evaluator = if parsed.structure.state_covariance == "propagated" {
            Evaluator::Propagated
        } else {
            Evaluator::Independent
        };
        assert_eq!(structured.evaluator(), expected_evaluator, "{name}");
        // J at the prior mean (the port's `nosdp` warm start).
        let mu = parsed.problem.prior.mean_vector();
        let j0 = structured.cost(&mu).unwrap();
        let j0_port = runs["nosdp"]["cost_at_warm_start"].as_f64().unwrap();
        assert!(rel(j0, j0_port) < 1e-9, "{name}: J(μ_θ) = {j0}, port {j0_port}");
        assert!(
            rel(dense.cost(&mu).unwrap(), j0) < 1e-9,
            "{name}: dense and structured J differ at μ_θ"
        );
        for (run, r) in runs.as_object().unwrap() {
            let theta: Vec<f64> = r["theta"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            let t = structured.terms(&theta).unwrap();
            let want = &r["cost_terms_final"];
            for (got, key) in [(t.logdet, "logdet"), (t.residual, "residual"), (t.prior, "prior")] {
                let w = want[key].as_f64().unwrap();
                assert!(rel(got, w) < 1e-8, "{name}/{run}: {key} = {got}, port {w}");
            }
            let j = t.total();
            assert!(
                rel(j, r["cost_final"].as_f64().unwrap()) < 1e-8,
                "{name}/{run}: J = {j}"
            );
            assert!(
                rel(dense.cost(&theta).unwrap(), j) < 1e-9,
                "{name}/{run}: dense J differs"
            );
        }
        println!("{name}: {:?}, J(μ_θ) = {j0:.12} (port {j0_port:.12})", parsed.structure);
    }
}

#[test]
fn estimate_json_from_a_real_solve() {
    let Some(v) = load("depth_sigma0.1_nT10.json") else {
        return;
    };
    let Some(dir) = reference_dir() else { return };
    let results: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("results.json")).unwrap()).unwrap();
    let best = ["clarabel", "batch", "nosdp"]
        .iter()
        .filter_map(|w| results["depth_sigma0.1_nT10"][w]["cost_final"].as_f64())
        .fold(f64::INFINITY, f64::min);
    let parsed = parse_problem(&v).unwrap();
    let settings = estimator::SolveSettings {
        warm_start: estimator::WarmStart::PriorMean,
        rows: estimator::RowMode::Joint,
        ..Default::default()
    };
    let sol = estimator::solve(&parsed.problem, &settings, &estimator::Control::none(), &|_| {}).unwrap();
    let j = solution_to_json(&sol, &parsed.problem, &parsed.structure, &parsed.warnings);
    let cost = j["cost"].as_f64().unwrap();
    assert_eq!(cost, sol.cost);
    assert!(
        cost <= best * (1.0 + 1e-6),
        "final J {cost} worse than the port's {best}"
    );
    assert_eq!(j["warm_start"], "prior_mean");
    assert_eq!(j["evaluator"], "independent");
    assert_eq!(j["structure"]["state_covariance"], "independent");
    assert_eq!(j["theta"].as_array().unwrap().len(), 10);
    assert_eq!(j["output_maps"][9].as_array().unwrap().len(), 1);
    assert_eq!(j["output_maps"][9][0].as_array().unwrap().len(), 6);
    assert_eq!(j["predicted"][3].as_array().unwrap().len(), 1);
    let terms = &j["cost_terms"];
    let sum =
        terms["logdet"].as_f64().unwrap() + terms["residual"].as_f64().unwrap() + terms["prior"].as_f64().unwrap();
    assert!((sum - cost).abs() <= 1e-9 * cost.abs());
    assert!(j["sdp"].is_null());
    assert!(
        j["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w.as_str().unwrap().contains("ignored fields"))
    );
    println!(
        "depth_sigma0.1_nT10 via the format: J = {cost:.10} (port best {best:.10}), {} iterations",
        j["iterations"]
    );
}

// ---------------------------------------------------------------------------------------------
// The `navigation` block (sonar-SLAM baseline data in a problem file)
// ---------------------------------------------------------------------------------------------

fn with_navigation(seed: u64, n: usize) -> (Value, format::NavigationPair, Vec<f64>) {
    let (pair, truth) = estimator::testing::survey_navigation_pair(seed, n, 0.05);
    let mut v = base_structured(6);
    v["navigation"] = format::navigation_to_json(&pair);
    (v, pair, truth)
}

#[test]
fn navigation_block_round_trips_and_gives_the_same_baseline_result() {
    let (v, pair, truth) = with_navigation(3, 80);
    let parsed = parse_problem(&v).unwrap();
    let nav = parsed.navigation.expect("navigation parsed");
    assert_eq!(nav, pair, "parse(to_json(pair)) == pair");
    // The baseline on the parsed block is the baseline on the original data, bit for bit.
    let a = estimator::baselines::sonar_slam::sonar_slam(&nav.map, &nav.test, &nav.settings).unwrap();
    let b = estimator::baselines::sonar_slam::sonar_slam(&pair.map, &pair.test, &pair.settings).unwrap();
    assert_eq!(a, b);
    // And it reconstructs the test run's seabed to about the map's noise (0.05 m) plus the
    // 0.3 m lateral offset on a 0.05 slope.
    let rmse = (a.ranges.iter().zip(&truth).map(|(r, t)| (r - t).powi(2)).sum::<f64>() / truth.len() as f64).sqrt();
    assert!(rmse < 0.1, "rmse {rmse}");
    let j = format::sonar_slam_to_json(&a, &nav.settings);
    assert_eq!(j["ranges"].as_array().unwrap().len(), 80);
    assert_eq!(j["positions"][0].as_array().unwrap().len(), 3);
    assert_eq!(j["filtered_map"], false);
    // Without the block there is none, and a reference-form file never has one.
    assert!(parse_problem(&base_structured(6)).unwrap().navigation.is_none());
}

#[test]
fn navigation_nulls_are_missing_samples() {
    let (mut v, _, _) = with_navigation(4, 30);
    v["navigation"]["test"]["ranges"][5] = Value::Null;
    v["navigation"]["test"]["body_velocity"][7][1] = Value::Null;
    let nav = parse_problem(&v).unwrap().navigation.unwrap();
    assert!(nav.test.ranges[5].is_nan());
    assert!(nav.test.body_velocity[(7, 1)].is_nan());
}

#[test]
fn navigation_errors_name_the_path() {
    let cases: Vec<(Box<dyn Fn(&mut Value)>, &str)> = vec![
        (Box::new(|v| v["navigation"]["test"]["ranges"] = json!([1.0, 2.0])), "navigation.test.ranges"),
        (Box::new(|v| v["navigation"]["map"]["body_velocity"][3] = json!([1.0, 0.0])), "navigation.map.body_velocity[3]"),
        (Box::new(|v| v["navigation"]["map"]["time"][4] = json!(0.5)), "navigation.map.time[4]"),
        (Box::new(|v| v["navigation"]["settings"] = json!({"neighbours": 0})), "navigation.settings.neighbours"),
        (Box::new(|v| v["navigation"]["settings"] = json!({"kalman": {"dvl_noise_std": -1.0}})), "navigation.settings.kalman.dvl_noise_std"),
        (Box::new(|v| v["navigation"]["test"]["colour"] = json!(1)), "navigation.test.colour"),
        (Box::new(|v| v["navigation"].as_object_mut().unwrap().remove("map").map(|_| ()).unwrap()), "navigation.map"),
        (Box::new(|v| v["navigation"]["test"]["attitude"] = json!("level")), "navigation.test.attitude"),
    ];
    for (mutate, path) in cases {
        let (mut v, _, _) = with_navigation(5, 12);
        mutate(&mut v);
        let e = expect_err(&v);
        assert_eq!(e.path, path, "{e}");
    }
}
