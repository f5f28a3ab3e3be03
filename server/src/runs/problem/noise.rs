//! Stage 7 of [`super::build_problem`]: the noise scales and the prior ([`NoisePreset`]), and
//! the problem assembled from them.

use faer::Mat;

use estimator::preprocess::{self, ResampleOptions};
use estimator::problem::{MeasurementNoise, PerStep, Prior, SdpScaling, StateCovariance};
use estimator::Problem;

use estimator::evidence::{self, Criterion, EvidenceOptions, RowEvidence};
use serde::{Deserialize, Serialize};

use super::{NoisePreset, OutputRow, ProblemSpec};
use crate::runs::model::RunError;

/// The spectral check of a signal restricted to [t0, t1] (see [`BuiltProblem::range_spectrum`]).
pub(super) fn spectrum_in_window(t: &[f64], v: &[f64], t0: f64, t1: f64) -> Option<preprocess::SpectralReport> {
    let idx: Vec<usize> = (0..t.len()).filter(|&k| t[k] >= t0 && t[k] <= t1).collect();
    let (a, b) = (*idx.first()?, *idx.last()? + 1);
    let (s, e) = preprocess::longest_valid_run(&v[a..b]);
    let (s, e) = (a + s, a + e);
    let s = s.max(e.saturating_sub(8192));
    if e - s < 16 {
        return None;
    }
    let rate = 1.0 / preprocess::median_interval(&t[s..e]);
    preprocess::spectral_check(&v[s..e], rate, 0.99, preprocess::Detrend::Linear).ok()
}

/// The noise scales and prior of a problem.
pub(super) struct NoiseModel {
    pub measurement_var: Vec<f64>,
    pub state: StateCovariance,
    pub prior: Prior,
}

pub(super) fn assemble(nominal: Mat<f64>, y: Mat<f64>, noise: NoiseModel, estimate_bias: bool) -> Result<Problem, RunError> {
    let n_y = y.ncols();
    let sv = Mat::from_fn(n_y, n_y, |i, j| if i == j { noise.measurement_var[i] } else { 0.0 });
    Problem::new(
        nominal,
        y,
        MeasurementNoise::Blocks(PerStep::Constant(sv)),
        noise.state,
        noise.prior,
        estimate_bias,
        SdpScaling::default(),
    )
    .map_err(|e| RunError::new(format!("problem.{}", e.field()), e.to_string()))
}

fn diag(v: &[f64]) -> Mat<f64> {
    Mat::from_fn(v.len(), v.len(), |i, j| if i == j { v[i] } else { 0.0 })
}

/// Robust noise level of a signal from the residual of a local quadratic fit (7-point
/// Savitzky–Golay, weights (−2, 3, 6, 7, 6, 3, −2)/21): for white noise of std σ that residual
/// has variance σ²·2/3, so σ̂ = 1.4826·median|r|·√(3/2). NaN when fewer than 5 full windows.
pub fn smooth_fit_noise_std(y: &[f64]) -> f64 {
    const W: [f64; 7] = [-2.0, 3.0, 6.0, 7.0, 6.0, 3.0, -2.0];
    let mut r: Vec<f64> = Vec::new();
    for k in 3..y.len().saturating_sub(3) {
        let win = &y[k - 3..=k + 3];
        if win.iter().all(|v| v.is_finite()) {
            let fit: f64 = win.iter().zip(W.iter()).map(|(v, w)| v * w).sum::<f64>() / 21.0;
            r.push((y[k] - fit).abs());
        }
    }
    if r.len() < 5 {
        return f64::NAN;
    }
    r.sort_by(|a, b| a.total_cmp(b));
    let med = if r.len() % 2 == 1 { r[r.len() / 2] } else { 0.5 * (r[r.len() / 2 - 1] + r[r.len() / 2]) };
    1.4826 * med * 1.5f64.sqrt()
}

/// The noise std of a row taken at its stream's own time stamps (recorded sampling): the
/// 7-point local-fit estimate ([`smooth_fit_noise_std`]) on those samples, no resampling gain.
pub(super) fn recorded_noise_std(values: &[f64]) -> Option<f64> {
    let s = smooth_fit_noise_std(values);
    s.is_finite().then_some(s)
}

/// The noise std of a stream (NaN = missing) after resampling to `targets`: the 7-point
/// local-fit estimate ([`smooth_fit_noise_std`]) on the samples inside the targets' span, at the
/// stream's own rate, times the resampling chain's white-noise gain. Why at the stream's rate:
/// at 2 Hz and 1 m/s a 7-point fit spans 3 m of seabed and takes relief for noise (σ_v came out
/// at 0.18–0.20 m on noise-free rough simulated seabeds); at the beam's 6.7 Hz it spans 0.9 m.
/// `None` when either factor is not finite.
pub(super) fn native_rate_noise_std(t: &[f64], values: &[f64], targets: &[f64], opts: &ResampleOptions) -> Option<f64> {
    let (t0, t1) = (*targets.first()?, *targets.last()?);
    let inside: Vec<f64> = t.iter().zip(values).filter(|(ti, _)| **ti >= t0 && **ti <= t1).map(|(_, v)| *v).collect();
    let native = smooth_fit_noise_std(&inside);
    // 8 draws: the gain's Monte Carlo error is about 1/√(16·n_T), under 3 % from 50 steps on.
    let gain = preprocess::resample_noise_gain(t, values, targets, opts, 8, 0x5eab_ed).ok()?;
    let s = native * gain;
    s.is_finite().then_some(s)
}

/// Measurement-noise floor (m): below the resolution of a beam range.
pub const SIGMA_V_FLOOR: f64 = 1e-3;

/// The evidence's choice for one row (in the results: `built.noise_choice`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RowNoiseChoice {
    /// The row (`"x"`, `"y"`, `"depth"`).
    pub row: String,
    #[serde(flatten)]
    pub evidence: RowEvidence,
}

/// Noise scales and prior per `spec.noise`, and the problem with them: returns the problem,
/// the note on what was chosen and why, and (for `"evidence"`) the per-row choices.
pub(super) fn problem_with_noise(
    spec: &ProblemSpec,
    rows: &[OutputRow],
    y: &Mat<f64>,
    nominal: &Mat<f64>,
    measured: &Mat<f64>,
    depth_noise_std: Option<f64>,
) -> Result<(Problem, String, Option<Vec<RowNoiseChoice>>), RunError> {
    if matches!(spec.noise, NoisePreset::Evidence | NoisePreset::CrossValidation) && spec.estimate_bias {
        return Err(RunError::new(
            "problem.estimate_bias",
            "the chosen noise scales (noise = \"evidence\", the default, or \"cross_validation\") have no output bias; use \"noise\": \"data\" or \"thesis\" with estimate_bias",
        ));
    }
    let (noise, note) = noise_model(spec, rows, y, nominal, measured, depth_noise_std)?;
    let problem = assemble(nominal.clone(), y.clone(), noise, spec.estimate_bias)?;
    match spec.noise {
        NoisePreset::Evidence => evidence_scales(problem, spec, rows, &note, Criterion::Evidence),
        NoisePreset::CrossValidation => evidence_scales(problem, spec, rows, &note, Criterion::CrossValidation),
        _ => Ok((problem, note, None)),
    }
}

/// σ_v, Σ_η and Σ_θ0 per row by the exact evidence ([`estimator::evidence::choose_row`]) from
/// the `data` preset's problem; Σ_x by the smallest per-row factor (a `state_std` or a
/// `measurement_std` given by the caller is used as given).
fn evidence_scales(
    base: Problem,
    spec: &ProblemSpec,
    rows: &[OutputRow],
    base_note: &str,
    criterion: Criterion,
) -> Result<(Problem, String, Option<Vec<RowNoiseChoice>>), RunError> {
    let (n_y, n_x) = (base.n_y(), base.n_x());
    let given = given_measurement_std(spec, rows);
    let mut choices = Vec::with_capacity(n_y);
    for (i, row) in rows.iter().enumerate() {
        let options = EvidenceOptions { sigma_v_floor: SIGMA_V_FLOOR, sigma_v: given.as_ref().map(|g| g[i]), criterion };
        let (_, ev) = evidence::choose_row(&base.row(i), &options)
            .map_err(|e| RunError::new("problem.noise", format!("the noise choice for row \"{}\" failed: {e}", row.name())))?;
        choices.push(RowNoiseChoice { row: row.name().to_string(), evidence: ev });
    }
    let state_factor = if spec.state_std.is_some() { 1.0 } else { choices.iter().map(|c| c.evidence.state_factor).fold(1.0, f64::min) };
    let mut p = estimator::noise_scale::rescaled(&base, state_factor, 1.0);
    let sv: Vec<f64> = choices.iter().map(|c| c.evidence.sigma_v.powi(2)).collect();
    p.measurement_noise = MeasurementNoise::Blocks(PerStep::Constant(diag(&sv)));
    if let Prior::RandomWalk { mean, initial_cov, step_cov } = &base.prior {
        // D^{1/2} Σ D^{1/2} with D the per-row factors (the preset's blocks are diagonal).
        let scale = |m: &Mat<f64>, f: &dyn Fn(usize) -> f64| Mat::from_fn(m.nrows(), m.ncols(), |a, b| m[(a, b)] * (f(a / n_x) * f(b / n_x)).sqrt());
        let fi = |i: usize| choices[i].evidence.initial_factor;
        let fs = |i: usize| choices[i].evidence.step_factor;
        p.prior = Prior::RandomWalk { mean: mean.clone(), initial_cov: scale(initial_cov, &fi), step_cov: step_cov.map(|m| scale(m, &fs)) };
    }
    p.validate().map_err(|e| RunError::new(format!("problem.{}", e.field()), e.to_string()))?;
    for (i, c) in choices.iter_mut().enumerate() {
        c.evidence.state_factor = state_factor;
        c.evidence.log_evidence = -0.5 * evidence::neg2_log_evidence(&p.row(i)).map_err(|e| RunError::new("problem.noise", e.to_string()))?;
    }
    let parts: Vec<String> = choices
        .iter()
        .map(|c| {
            let e = &c.evidence;
            format!(
                "{}: sigma_v = {:.3e}{}, Sigma_eta x {:.3e}, Sigma_theta0 x {:.3e}, log evidence {:.3}{}, {} filter passes{}",
                c.row,
                e.sigma_v,
                if e.sigma_v_given { " (as given)" } else if e.sigma_v_at_floor { " (at its floor)" } else { "" },
                e.step_factor,
                e.initial_factor,
                e.log_evidence,
                e.gcv.map_or(String::new(), |g| format!(", GCV {g:.3e}")),
                e.evaluations,
                if e.at_bounds.is_empty() { String::new() } else { format!(", on the search bound of {}", e.at_bounds.join(", ")) }
            )
        })
        .collect();
    let how = match criterion {
        Criterion::Evidence => format!(
            "chosen by the evidence: {}; type-II maximum likelihood per row, exact (Kalman prediction-error decomposition of the \
             random-walk output-map model, sigma_v profiled in closed form, floor {SIGMA_V_FLOOR})",
            parts.join("; ")
        ),
        Criterion::CrossValidation => format!(
            "chosen by cross-validation: {}; the prior's scales per row by generalised cross-validation of the smoothed map \
             (Kalman filter and disturbance smoother of the random-walk output-map model), sigma_v then by the likelihood at \
             that ratio (closed form, floor {SIGMA_V_FLOOR})",
            parts.join("; ")
        ),
    };
    let note = format!(
        "{how}, factors relative to the data preset below; Sigma_x x {state_factor:.3e}{} (in that model the state deviation only \
         adds white output noise, which the evidence cannot tell from sigma_v). Base (data preset): {base_note}",
        if spec.state_std.is_some() { " (state_std as given)" } else { ", so that its output contribution is at most 1e-4 of sigma_v^2" }
    );
    Ok((p, note, Some(choices)))
}

/// The caller's `measurement_std` (one per entry of `spec.rows`) in the order of `rows` (the
/// problem's rows, e.g. the depth stage's `[depth]`), if given.
pub(super) fn given_measurement_std(spec: &ProblemSpec, rows: &[OutputRow]) -> Option<Vec<f64>> {
    let s = spec.measurement_std.as_ref()?;
    Some(rows.iter().map(|r| s[spec.rows.iter().position(|q| q == r).expect("a problem row is one of the spec's rows")]).collect())
}

pub(super) fn noise_model(
    spec: &ProblemSpec,
    rows: &[OutputRow],
    y: &Mat<f64>,
    nominal: &Mat<f64>,
    measured: &Mat<f64>,
    depth_noise_std: Option<f64>,
) -> Result<(NoiseModel, String), RunError> {
    let (n_t, n_y, n_x) = (y.nrows(), y.ncols(), 6);
    let n_theta = n_y * n_x;
    let col = |i: usize| -> Vec<f64> { (0..n_t).map(|k| y[(k, i)]).collect() };
    let user_sv = given_measurement_std(spec, rows).map(|s| s.iter().map(|v| v * v).collect::<Vec<f64>>());
    let user_sx = spec.state_std.as_ref().map(|s| {
        StateCovariance::Independent { blocks: PerStep::Constant(diag(&s.iter().map(|v| v * v).collect::<Vec<_>>())) }
    });
    let mut note = String::new();
    let model = match spec.noise {
        NoisePreset::Thesis => {
            let sv = user_sv.unwrap_or_else(|| vec![1e-4; n_y]);
            let state = user_sx.unwrap_or_else(|| StateCovariance::Independent { blocks: PerStep::Constant(diag(&[5.0; 6])) });
            let ones = vec![1.0; n_theta];
            let prior = Prior::random_walk(n_t, &ones, &vec![0.0; n_theta], diag(&ones), diag(&ones));
            note.push_str(
                "thesis settings: independent Sigma_x = 5 I per step, sigma_v = 0.01 (Sigma_v = 1e-4), random-walk prior \
                 Sigma_eta = I, Sigma_theta0 = I, prior C = [1 ... 1]; method note section 8: these let the model explain the \
                 data as state deviation, expect reconstructions far from the truth",
            );
            NoiseModel { measurement_var: sv, state, prior }
        }
        NoisePreset::Data | NoisePreset::Evidence | NoisePreset::CrossValidation => {
            // σ_v per row from a smooth fit's residual.
            let sv: Vec<f64> = match user_sv {
                Some(v) => v,
                None => (0..n_y)
                    .map(|i| {
                        let s = match (rows[i], depth_noise_std) {
                            (OutputRow::Depth, Some(s)) => s,
                            _ => smooth_fit_noise_std(&col(i)),
                        };
                        let s = if s.is_finite() { s.max(SIGMA_V_FLOOR) } else { SIGMA_V_FLOOR };
                        s * s
                    })
                    .collect(),
            };
            // Σ_x: Cov(x_k − x̄_k) estimated from this run, the mean squared deviation of the
            // measured state from the nominal (free-run) state, per state, as independent blocks.
            let mut sx = [0.0f64; 6];
            let mut cnt = [0usize; 6];
            for k in 0..n_t {
                for j in 0..6 {
                    let d = measured[(k, j)] - nominal[(k, j)];
                    if d.is_finite() {
                        sx[j] += d * d;
                        cnt[j] += 1;
                    }
                }
            }
            let sx: Vec<f64> = (0..6).map(|j| if cnt[j] > 0 { (sx[j] / cnt[j] as f64).max(1e-8) } else { 1e-4 }).collect();
            let state = match user_sx {
                Some(s) => s,
                None => StateCovariance::Independent { blocks: PerStep::Constant(diag(&sx)) },
            };
            // Prior: the least-squares constant map per row, with scales matched to the misfit.
            let scale: Vec<f64> = (0..n_x)
                .map(|j| ((0..n_t).map(|k| nominal[(k, j)].powi(2)).sum::<f64>() / n_t as f64).sqrt().max(1e-3))
                .collect();
            let mut mean0 = vec![0.0; n_theta];
            let mut cov0 = vec![0.0; n_theta];
            let mut step = vec![0.0; n_theta];
            let mut parts = Vec::new();
            for i in 0..n_y {
                let c = constant_map(&col(i), nominal, rows[i]);
                let mis: Vec<f64> = (0..n_t)
                    .map(|k| y[(k, i)] - (0..n_x).map(|j| c[j] * nominal[(k, j)]).sum::<f64>())
                    .collect();
                let fin: Vec<f64> = mis.iter().copied().filter(|v| v.is_finite()).collect();
                let sd = std_dev(&fin).max(sv[i].sqrt());
                let diffs: Vec<f64> = mis.windows(2).filter(|w| w[0].is_finite() && w[1].is_finite()).map(|w| w[1] - w[0]).collect();
                let sd_step = std_dev(&diffs).max(0.1 * sv[i].sqrt());
                for j in 0..n_x {
                    mean0[i * n_x + j] = c[j];
                    cov0[i * n_x + j] = (sd / scale[j]).powi(2);
                    step[i * n_x + j] = (sd_step / scale[j]).powi(2) / n_x as f64;
                }
                parts.push(format!("{}: sigma_v = {:.3e}, misfit std {:.3e}, step std {:.3e}", rows[i].name(), sv[i].sqrt(), sd, sd_step));
            }
            let prior = Prior::random_walk(n_t, &mean0, &vec![0.0; n_theta], diag(&cov0), diag(&step));
            note.push_str(&format!(
                "from the data: sigma_v per row from the residual of a 7-point local quadratic fit (floor {SIGMA_V_FLOOR} m; \
                 for depth on the beam at its own rate, times the resampling's noise gain); \
                 {}; random-walk prior centred on the least-squares constant output map, Sigma_theta0 and Sigma_eta scaled to \
                 the misfit of that map and to its step-to-step change. {}",
                if spec.state_std.is_some() {
                    "independent Sigma_x = diag(state_std^2) as given".to_string()
                } else {
                    format!(
                        "independent Sigma_x = diag({}) per step, the mean squared deviation of the measured state from the nominal state on this run",
                        sx.iter().map(|v| format!("{v:.2e}")).collect::<Vec<_>>().join(", ")
                    )
                },
                parts.join("; ")
            ));
            NoiseModel { measurement_var: sv, state, prior }
        }
    };
    Ok((model, note))
}

fn std_dev(v: &[f64]) -> f64 {
    if v.len() < 2 {
        return 0.0;
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
}

/// The constant output map c minimising Σ_k (y_k − c·x̄_k)² + ε‖D(c − c_0)‖² over the observed
/// steps, with c_0 the row's natural map (e_x, e_y, 0 for depth) and a tiny ridge ε relative to
/// the regressors' scale (it only decides directions the nominal state does not excite).
fn constant_map(y: &[f64], nominal: &Mat<f64>, row: OutputRow) -> Vec<f64> {
    use faer::linalg::solvers::Solve;
    let n_x = nominal.ncols();
    let mut c0 = vec![0.0; n_x];
    match row {
        OutputRow::X => c0[0] = 1.0,
        OutputRow::Y => c0[1] = 1.0,
        OutputRow::Depth => {}
    }
    let obs: Vec<usize> = (0..y.len()).filter(|&k| y[k].is_finite()).collect();
    if obs.len() < 2 {
        return c0;
    }
    let mut g = Mat::<f64>::zeros(n_x, n_x);
    let mut b = Mat::<f64>::zeros(n_x, 1);
    for &k in &obs {
        for a in 0..n_x {
            b[(a, 0)] += nominal[(k, a)] * y[k];
            for c in 0..n_x {
                g[(a, c)] += nominal[(k, a)] * nominal[(k, c)];
            }
        }
    }
    let tr = (0..n_x).map(|a| g[(a, a)]).sum::<f64>() / n_x as f64;
    let eps = 1e-8 * tr.max(1e-12);
    for a in 0..n_x {
        g[(a, a)] += eps;
        b[(a, 0)] += eps * c0[a];
    }
    let sol = g.partial_piv_lu().solve(&b);
    let c: Vec<f64> = (0..n_x).map(|a| sol[(a, 0)]).collect();
    if c.iter().all(|v| v.is_finite()) { c } else { c0 }
}


#[cfg(test)]
mod tests {
    //! The noise stage on its own: a straight track's nominal state, a depth row over a smooth
    //! seabed with seeded noise, and the presets' choices.
    use super::*;
    use rand::{Rng, SeedableRng};

    const N: usize = 300;

    /// x̄ = [t, 0, 5, 1, 0, 0] at 5 Hz, the measured state 2 cm beside it, the depth row
    /// 0.5 sin(0.3 t) + N(0, σ²).
    fn data(sigma: f64, seed: u64) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // Box–Muller: a standard normal from two uniforms.
        let mut normal = move || (-2.0 * (1.0 - rng.random::<f64>()).ln()).sqrt() * (std::f64::consts::TAU * rng.random::<f64>()).cos();
        let t = |k: usize| k as f64 / 5.0;
        let nominal = Mat::from_fn(N, 6, |k, j| [t(k), 0.0, 5.0, 1.0, 0.0, 0.0][j]);
        let measured = Mat::from_fn(N, 6, |k, j| nominal[(k, j)] + if j < 3 { 0.02 } else { 0.0 });
        let y = Mat::from_fn(N, 1, |k, _| 0.5 * (0.3 * t(k)).sin() + sigma * normal());
        (nominal, y, measured)
    }

    #[test]
    fn a_given_measurement_std_follows_the_problems_rows() {
        let spec = ProblemSpec { measurement_std: Some(vec![1.0, 2.0, 3.0]), ..ProblemSpec::default() };
        assert_eq!(given_measurement_std(&spec, &[OutputRow::Depth]), Some(vec![3.0]), "the depth stage's one row");
        assert_eq!(given_measurement_std(&spec, &[OutputRow::X, OutputRow::Depth]), Some(vec![1.0, 3.0]));
        assert_eq!(given_measurement_std(&ProblemSpec::default(), &[OutputRow::X]), None);
        // Used as given by both the data preset's model and the evidence.
        let (nominal, y, measured) = data(0.05, 1);
        let spec = ProblemSpec { rows: vec![OutputRow::Depth], measurement_std: Some(vec![0.2]), ..ProblemSpec::default() };
        let (m, _) = noise_model(&ProblemSpec { noise: NoisePreset::Data, ..spec.clone() }, &[OutputRow::Depth], &y, &nominal, &measured, None).unwrap();
        assert_eq!(m.measurement_var, vec![0.2f64 * 0.2]);
        let (p, note, choice) = problem_with_noise(&spec, &[OutputRow::Depth], &y, &nominal, &measured, None).unwrap();
        let c = &choice.unwrap()[0];
        assert!(c.evidence.sigma_v_given && c.evidence.sigma_v == 0.2, "{c:?}");
        assert!(note.contains("(as given)"), "{note}");
        assert!(matches!(&p.measurement_noise, MeasurementNoise::Blocks(PerStep::Constant(m)) if (m[(0, 0)] - 0.04).abs() < 1e-15));
    }

    #[test]
    fn the_thesis_preset_is_the_thesis_settings() {
        let (nominal, y, measured) = data(0.05, 2);
        let spec = ProblemSpec { rows: vec![OutputRow::Depth], noise: NoisePreset::Thesis, ..ProblemSpec::default() };
        let (m, note) = noise_model(&spec, &[OutputRow::Depth], &y, &nominal, &measured, None).unwrap();
        assert_eq!(m.measurement_var, vec![1e-4]);
        assert!(matches!(&m.state, StateCovariance::Independent { blocks: PerStep::Constant(b) } if (0..6).all(|i| b[(i, i)] == 5.0)));
        match &m.prior {
            Prior::RandomWalk { mean, initial_cov, step_cov } => {
                assert!((0..6).all(|j| mean[(0, j)] == 1.0), "prior C = [1 … 1]");
                assert!((0..6).all(|j| initial_cov[(j, j)] == 1.0 && step_cov.at(0)[(j, j)] == 1.0));
            }
            other => panic!("{other:?}"),
        }
        assert!(note.starts_with("thesis settings"), "{note}");
    }

    #[test]
    fn the_data_preset_scales_to_the_run() {
        let (nominal, y, measured) = data(0.05, 3);
        let spec = ProblemSpec { rows: vec![OutputRow::Depth], noise: NoisePreset::Data, ..ProblemSpec::default() };
        let (m, _) = noise_model(&spec, &[OutputRow::Depth], &y, &nominal, &measured, None).unwrap();
        let sv = m.measurement_var[0].sqrt();
        assert!((sv / 0.05 - 1.0).abs() < 0.25, "σ_v from the local fit's residual: {sv}");
        // Σ_x: the mean squared deviation of the measured from the nominal state (floor 1e-8).
        match &m.state {
            StateCovariance::Independent { blocks: PerStep::Constant(b) } => {
                for j in 0..3 {
                    assert!((b[(j, j)] - 4e-4).abs() < 1e-12, "position {j}: {}", b[(j, j)]);
                }
                assert_eq!(b[(3, 3)], 1e-8, "no velocity deviation: the floor");
            }
            other => panic!("{other:?}"),
        }
        // A noise-free row: σ_v at its floor; a depth noise estimate from the beam wins.
        let (nominal, y0, measured) = data(0.0, 3);
        let (m0, _) = noise_model(&spec, &[OutputRow::Depth], &y0, &nominal, &measured, None).unwrap();
        assert_eq!(m0.measurement_var, vec![SIGMA_V_FLOOR * SIGMA_V_FLOOR]);
        let (m1, _) = noise_model(&spec, &[OutputRow::Depth], &y0, &nominal, &measured, Some(0.03)).unwrap();
        assert!((m1.measurement_var[0] - 9e-4).abs() < 1e-15);
    }

    /// What the evidence chooses on this stage's own model (kept as a property, not hidden):
    /// σ_v comes out below the truth (0.006 m at σ = 0.02 with seed 4). Cause, measured in
    /// session 7 (issue 16): the order-1 random walk on the output. At 5 Hz the smooth relief
    /// moves by steps of the size of the noise that are strongly correlated from step to step;
    /// a local-level model reads that positive correlation of the differences as less white
    /// noise (its lag-1 moment gives r̂ ≈ r − Cov(step_k, step_k+1)). Not the growth of
    /// x̄_kᵀ Σ_η x̄_k along the track: a Σ_η,k scaled to keep it constant raised the evidence
    /// but left σ_v at 0.19–0.95× the truth. An order-2 (integrated random walk) prior chosen
    /// by the evidence brings σ_v within 6 % here, but made the simulated D4 maps worse at
    /// σ ≤ 0.01 (branch `wip/accuracy-order2`, not landed). It never comes out above 1.2× the
    /// truth, nor at the floor.
    #[test]
    fn the_evidence_chooses_sigma_v_at_most_the_truth_and_refuses_a_bias() {
        for (seed, sigma) in [(4u64, 0.02), (5, 0.1)] {
            let (nominal, y, measured) = data(sigma, seed);
            let spec = ProblemSpec { rows: vec![OutputRow::Depth], noise: NoisePreset::Evidence, ..ProblemSpec::default() };
            let (p, note, choice) = problem_with_noise(&spec, &[OutputRow::Depth], &y, &nominal, &measured, None).unwrap();
            let c = &choice.unwrap()[0].evidence;
            assert!(c.sigma_v <= 1.2 * sigma && c.sigma_v > SIGMA_V_FLOOR, "seed {seed}: σ_v {} vs {sigma}", c.sigma_v);
            assert!(c.log_evidence.is_finite() && note.starts_with("chosen by the evidence"), "{note}");
            p.validate().unwrap();
        }
        let (nominal, y, measured) = data(0.05, 6);
        let spec = ProblemSpec { rows: vec![OutputRow::Depth], estimate_bias: true, ..ProblemSpec::default() };
        assert_eq!(problem_with_noise(&spec, &[OutputRow::Depth], &y, &nominal, &measured, None).err().unwrap().field, "problem.estimate_bias");
    }
}
