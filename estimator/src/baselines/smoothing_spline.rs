//! The cubic smoothing spline of one signal, its smoothing chosen by maximum likelihood: the
//! classical single-pass reference a reconstruction has to beat.
//!
//! The spline f minimising Σ_i (y_i − f(t_i))² + λ ∫ f''(t)² dt over the samples' own (possibly
//! irregular) times is the posterior mean of f under the integrated-Wiener-process prior
//! (Wecker & Ansley 1983): with the state s = [f, f'],
//!
//! ```text
//! s(t_{i+1}) = F_i s(t_i) + w_i,   F_i = [[1, Δ_i], [0, 1]],
//! w_i ~ N(0, (σ²/λ) [[Δ_i³/3, Δ_i²/2], [Δ_i²/2, Δ_i]]),   y_i = f(t_i) + ε_i,  ε_i ~ N(0, σ²),
//! ```
//!
//! and a diffuse initial state. [`smooth`] computes it by the Kalman filter (Joseph form) and the
//! Rauch–Tung–Striebel smoother in O(n); missing samples (NaN) are skipped by the filter and
//! filled by the smoother. [`fit`] chooses λ by maximising the diffuse marginal likelihood
//! (Wahba's generalised maximum likelihood, the REML criterion of the smoothing spline; no
//! truth used): σ² is profiled in closed form (floored at `sigma_floor`), and log10 λ is found
//! by a grid (step 0.5) then golden section over [`LOG10_LAMBDA_BOUNDS`] (relative to Δ³ of
//! the median interval). [`oracle`] chooses λ instead by the RMSE against a known truth: the
//! best any smoothing spline could do, a diagnostic that uses the truth.

use serde::{Deserialize, Serialize};

use super::BaselineError;

/// Bounds of log10(λ / Δ_med³) searched by [`fit`] and [`oracle`].
pub const LOG10_LAMBDA_BOUNDS: (f64, f64) = (-4.0, 14.0);
/// Initial variance of the diffuse state, relative to the data's variance (plus 1).
const DIFFUSE: f64 = 1e8;
/// The first observations used to initialise the diffuse state (excluded from the likelihood).
const DIFFUSE_OBS: usize = 2;

/// A smoothing-spline fit of one signal.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplineFit {
    /// The smoothed signal at every sample time (missing samples filled).
    pub smoothed: Vec<f64>,
    /// Posterior standard deviation of the smoothed signal, σ·sqrt(P_s[0][0]) from the RTS
    /// smoother's covariance at the chosen λ and σ (empty for [`oracle`] fits, whose σ is not
    /// estimated).
    #[serde(default)]
    pub smoothed_std: Vec<f64>,
    /// λ of the penalty λ ∫ f''² (units of time³).
    pub lambda: f64,
    /// The measurement-noise std σ at the optimum.
    pub sigma: f64,
    /// The diffuse log likelihood at the optimum (`None` for [`oracle`] fits' own criterion).
    pub log_likelihood: f64,
    /// Filter passes used.
    pub evaluations: usize,
    /// How λ was chosen.
    pub criterion: String,
}

fn check(t: &[f64], y: &[f64]) -> Result<(), BaselineError> {
    if t.len() != y.len() {
        return Err(BaselineError::input("y", None, format!("has {} samples, t has {}", y.len(), t.len())));
    }
    if let Some(i) = (1..t.len()).find(|&i| !(t[i] > t[i - 1])) {
        return Err(BaselineError::input("t", Some(i), "times must be finite and strictly increasing"));
    }
    if t.iter().any(|v| !v.is_finite()) {
        return Err(BaselineError::input("t", None, "times must be finite"));
    }
    if y.iter().filter(|v| v.is_finite()).count() < DIFFUSE_OBS + 2 {
        return Err(BaselineError::input("y", None, format!("needs at least {} valid samples", DIFFUSE_OBS + 2)));
    }
    Ok(())
}

type M2 = [[f64; 2]; 2];

struct Pass {
    /// Σ log S̃, Σ e²/S̃ and N after the diffuse observations (at σ² = 1).
    logdet: f64,
    quad: f64,
    n: usize,
    /// Filtered and predicted means and covariances (for the smoother).
    mf: Vec<[f64; 2]>,
    pf: Vec<M2>,
    mp: Vec<[f64; 2]>,
    pp: Vec<M2>,
}

/// Filter at σ² = `r`, process noise scale `q` (= σ²/λ).
fn filter(t: &[f64], y: &[f64], q: f64, r: f64, p0: f64, keep: bool) -> Pass {
    let n_t = t.len();
    let first = y.iter().position(|v| v.is_finite()).unwrap_or(0);
    let mut m = [y[first], 0.0];
    let mut p: M2 = [[p0, 0.0], [0.0, p0]];
    let (mut logdet, mut quad, mut n, mut seen) = (0.0, 0.0, 0usize, 0usize);
    let mut out = Pass { logdet: 0.0, quad: 0.0, n: 0, mf: Vec::new(), pf: Vec::new(), mp: Vec::new(), pp: Vec::new() };
    if keep {
        out.mf.reserve(n_t);
        out.pf.reserve(n_t);
        out.mp.reserve(n_t);
        out.pp.reserve(n_t);
    }
    for k in 0..n_t {
        if k > 0 {
            let d = t[k] - t[k - 1];
            m = [m[0] + d * m[1], m[1]];
            // F P Fᵀ + Q.
            let a = p[0][0] + 2.0 * d * p[0][1] + d * d * p[1][1];
            let b = p[0][1] + d * p[1][1];
            let c = p[1][1];
            p = [[a + q * d * d * d / 3.0, b + q * d * d / 2.0], [b + q * d * d / 2.0, c + q * d]];
        }
        if keep {
            out.mp.push(m);
            out.pp.push(p);
        }
        if y[k].is_finite() {
            let e = y[k] - m[0];
            let s = p[0][0] + r;
            let g = [p[0][0] / s, p[1][0] / s];
            if seen >= DIFFUSE_OBS {
                logdet += s.ln();
                quad += e * e / s;
                n += 1;
            }
            seen += 1;
            m = [m[0] + g[0] * e, m[1] + g[1] * e];
            // Joseph form with h = [1, 0]: (I − g hᵀ) P (I − g hᵀ)ᵀ + r g gᵀ.
            let ip = [[(1.0 - g[0]) * p[0][0], (1.0 - g[0]) * p[0][1]], [p[1][0] - g[1] * p[0][0], p[1][1] - g[1] * p[0][1]]];
            let p00 = ip[0][0] * (1.0 - g[0]) + r * g[0] * g[0];
            let p01 = ip[0][1] - ip[0][0] * g[1] + r * g[0] * g[1];
            let p11 = ip[1][1] - ip[1][0] * g[1] + r * g[1] * g[1];
            p = [[p00, p01], [p01, p11]];
        }
        if keep {
            out.mf.push(m);
            out.pf.push(p);
        }
    }
    out.logdet = logdet;
    out.quad = quad;
    out.n = n;
    out
}

/// The RTS smoother's means of f and their variances (relative to σ² = 1) from a kept filter pass.
fn rts(t: &[f64], pass: &Pass) -> (Vec<f64>, Vec<f64>) {
    let n_t = t.len();
    let mut ms = pass.mf[n_t - 1];
    let mut ps = pass.pf[n_t - 1];
    let mut out = vec![0.0; n_t];
    let mut var = vec![0.0; n_t];
    out[n_t - 1] = ms[0];
    var[n_t - 1] = ps[0][0];
    for k in (0..n_t - 1).rev() {
        let d = t[k + 1] - t[k];
        let pf = pass.pf[k];
        let pp = pass.pp[k + 1];
        // C = P_f Fᵀ P_p⁻¹.
        let pft = [[pf[0][0] + d * pf[0][1], pf[0][1]], [pf[1][0] + d * pf[1][1], pf[1][1]]];
        let det = pp[0][0] * pp[1][1] - pp[0][1] * pp[1][0];
        let inv = [[pp[1][1] / det, -pp[0][1] / det], [-pp[1][0] / det, pp[0][0] / det]];
        let c = [
            [pft[0][0] * inv[0][0] + pft[0][1] * inv[1][0], pft[0][0] * inv[0][1] + pft[0][1] * inv[1][1]],
            [pft[1][0] * inv[0][0] + pft[1][1] * inv[1][0], pft[1][0] * inv[0][1] + pft[1][1] * inv[1][1]],
        ];
        let dm = [ms[0] - pass.mp[k + 1][0], ms[1] - pass.mp[k + 1][1]];
        let mf = pass.mf[k];
        ms = [mf[0] + c[0][0] * dm[0] + c[0][1] * dm[1], mf[1] + c[1][0] * dm[0] + c[1][1] * dm[1]];
        out[k] = ms[0];
        // P_s,k = P_f,k + C (P_s,k+1 − P_p,k+1) Cᵀ.
        let dp = [[ps[0][0] - pp[0][0], ps[0][1] - pp[0][1]], [ps[1][0] - pp[1][0], ps[1][1] - pp[1][1]]];
        let cd = [
            [c[0][0] * dp[0][0] + c[0][1] * dp[1][0], c[0][0] * dp[0][1] + c[0][1] * dp[1][1]],
            [c[1][0] * dp[0][0] + c[1][1] * dp[1][0], c[1][0] * dp[0][1] + c[1][1] * dp[1][1]],
        ];
        let p00 = pf[0][0] + cd[0][0] * c[0][0] + cd[0][1] * c[0][1];
        let p01 = pf[0][1] + cd[0][0] * c[1][0] + cd[0][1] * c[1][1];
        let p11 = pf[1][1] + cd[1][0] * c[1][0] + cd[1][1] * c[1][1];
        ps = [[p00, p01], [p01, p11]];
        var[k] = p00.max(0.0);
    }
    (out, var)
}

fn scale(y: &[f64]) -> (f64, f64) {
    let v: Vec<f64> = y.iter().copied().filter(|v| v.is_finite()).collect();
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64;
    (mean, var)
}

/// The median sample interval of `t` (the unit λ's bounds are relative to: λ / Δ³).
pub fn median_step(t: &[f64]) -> f64 {
    median_dt(t)
}

fn median_dt(t: &[f64]) -> f64 {
    let mut d: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    d.sort_by(|a, b| a.total_cmp(b));
    d[d.len() / 2]
}

/// The smoothing spline with a given λ and σ (σ only scales the uncertainty, not the mean).
pub fn smooth(t: &[f64], y: &[f64], lambda: f64) -> Result<Vec<f64>, BaselineError> {
    check(t, y)?;
    if !(lambda.is_finite() && lambda > 0.0) {
        return Err(BaselineError::setting("lambda", "must be positive"));
    }
    Ok(smooth_with_variance(t, y, lambda).0)
}

/// The smoothing spline's mean and its variance relative to σ² (unchecked input).
fn smooth_with_variance(t: &[f64], y: &[f64], lambda: f64) -> (Vec<f64>, Vec<f64>) {
    let (_, var) = scale(y);
    let pass = filter(t, y, 1.0 / lambda, 1.0, DIFFUSE * (var + 1.0), true);
    rts(t, &pass)
}

/// −2 log L profiled over σ² at log10 u = log10(λ/Δ³); returns (value, σ²).
fn profiled(t: &[f64], y: &[f64], lambda: f64, floor_sq: f64, p0: f64) -> (f64, f64) {
    // At σ² = 1 all variances are relative; p0 is relative too (diffuse either way).
    let pass = filter(t, y, 1.0 / lambda, 1.0, p0, false);
    if pass.n == 0 {
        return (f64::INFINITY, f64::NAN);
    }
    let n = pass.n as f64;
    let s_sq = (pass.quad / n).max(floor_sq);
    let v = n * (2.0 * std::f64::consts::PI * s_sq).ln() + pass.logdet + pass.quad / s_sq;
    (if v.is_finite() { v } else { f64::INFINITY }, s_sq)
}

/// Minimise `f` over [lo, hi]: grid of step 0.5 then golden section to 0.01; (argmin, value, evaluations).
fn search(lo: f64, hi: f64, mut f: impl FnMut(f64) -> f64) -> (f64, f64, usize) {
    let mut evals = 0;
    let mut best = (lo, f64::INFINITY);
    let mut x = lo;
    while x <= hi + 1e-9 {
        let v = f(x);
        evals += 1;
        if v < best.1 {
            best = (x, v);
        }
        x += 0.5;
    }
    let r = (5f64.sqrt() - 1.0) / 2.0;
    let (mut a, mut b) = ((best.0 - 0.5).max(lo), (best.0 + 0.5).min(hi));
    let mut c = b - r * (b - a);
    let mut d = a + r * (b - a);
    let (mut fc, mut fd) = (f(c), f(d));
    evals += 2;
    while b - a > 0.01 {
        if fc <= fd {
            b = d;
            d = c;
            fd = fc;
            c = b - r * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + r * (b - a);
            fd = f(d);
        }
        evals += 1;
    }
    for (x, v) in [(c, fc), (d, fd)] {
        if v < best.1 {
            best = (x, v);
        }
    }
    (best.0, best.1, evals)
}

/// The smoothing spline of `y` at times `t`, λ chosen by the diffuse marginal likelihood
/// (module documentation), σ ≥ `sigma_floor`.
pub fn fit(t: &[f64], y: &[f64], sigma_floor: f64) -> Result<SplineFit, BaselineError> {
    check(t, y)?;
    if !(sigma_floor.is_finite() && sigma_floor > 0.0) {
        return Err(BaselineError::setting("sigma_floor", "must be positive"));
    }
    let (_, var) = scale(y);
    let d3 = median_dt(t).powi(3);
    let p0 = DIFFUSE * (var + 1.0) / sigma_floor.powi(2).max(1e-12);
    let floor_sq = sigma_floor * sigma_floor;
    let (u, v, evals) = search(LOG10_LAMBDA_BOUNDS.0, LOG10_LAMBDA_BOUNDS.1, |u| profiled(t, y, 10f64.powf(u) * d3, floor_sq, p0).0);
    let lambda = 10f64.powf(u) * d3;
    let (_, s_sq) = profiled(t, y, lambda, floor_sq, p0);
    let (smoothed, rel_var) = smooth_with_variance(t, y, lambda);
    Ok(SplineFit {
        smoothed,
        smoothed_std: rel_var.iter().map(|v| (v * s_sq).sqrt()).collect(),
        lambda,
        sigma: s_sq.sqrt(),
        log_likelihood: -0.5 * v,
        evaluations: evals + 2,
        criterion: "maximum diffuse marginal likelihood (generalised ML / REML), sigma profiled".into(),
    })
}

/// The smoothing spline whose λ minimises the RMSE against `truth` (NaN entries skipped): the
/// oracle a single-pass smoother cannot beat. Uses the truth; a diagnostic only.
pub fn oracle(t: &[f64], y: &[f64], truth: &[f64]) -> Result<SplineFit, BaselineError> {
    check(t, y)?;
    if truth.len() != t.len() {
        return Err(BaselineError::input("truth", None, format!("has {} samples, t has {}", truth.len(), t.len())));
    }
    let d3 = median_dt(t).powi(3);
    let rmse = |s: &[f64]| {
        let (mut se, mut n) = (0.0, 0usize);
        for (a, b) in s.iter().zip(truth) {
            if a.is_finite() && b.is_finite() {
                se += (a - b).powi(2);
                n += 1;
            }
        }
        if n == 0 { f64::INFINITY } else { (se / n as f64).sqrt() }
    };
    let (u, v, evals) = search(LOG10_LAMBDA_BOUNDS.0, LOG10_LAMBDA_BOUNDS.1, |u| smooth(t, y, 10f64.powf(u) * d3).map(|s| rmse(&s)).unwrap_or(f64::INFINITY));
    let lambda = 10f64.powf(u) * d3;
    Ok(SplineFit {
        smoothed: smooth(t, y, lambda)?,
        smoothed_std: Vec::new(),
        lambda,
        sigma: f64::NAN,
        log_likelihood: f64::NAN,
        evaluations: evals + 1,
        criterion: format!("oracle: lambda minimising the RMSE against the truth ({v:.4e}); uses the truth"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn signal(n: usize, sigma: f64, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let nd = Normal::new(0.0, 1.0).unwrap();
        let t: Vec<f64> = (0..n).map(|k| 0.15 * k as f64 + 0.01 * ((k * 7) % 5) as f64).collect();
        let truth: Vec<f64> = t.iter().map(|t| 0.5 * (0.3 * t).sin() + 0.2 * (1.1 * t).sin()).collect();
        let y = truth.iter().map(|v| v + sigma * nd.sample(&mut rng)).collect();
        (t, y, truth)
    }

    fn rmse(a: &[f64], b: &[f64]) -> f64 {
        (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
    }

    /// The dense reference: minimise Σ (y − f)² + λ fᵀ K f with the spline's exact penalty is
    /// not banded in the values alone; instead check against the dense Gaussian posterior mean
    /// of the same state-space prior.
    #[test]
    fn the_kalman_smoother_matches_the_dense_posterior_mean() {
        let (t, y, _) = signal(25, 0.1, 1);
        let lambda = 0.3;
        let fast = smooth(&t, &y, lambda).unwrap();
        // Dense: f = integrated Wiener process + diffuse line a + b t. Cov of the IWP part:
        // k(s, u) = q (min² (3 max − min) / 6), relative to t_0; the diffuse line by a large
        // prior variance.
        let n = t.len();
        let q = 1.0 / lambda;
        let big = 1e8;
        let k = |a: f64, b: f64| {
            let (s, u) = (a - t[0], b - t[0]);
            let (lo, hi) = (s.min(u), s.max(u));
            q * lo * lo * (3.0 * hi - lo) / 6.0 + big * (1.0 + s * u)
        };
        let kk = faer::Mat::from_fn(n, n, |i, j| k(t[i], t[j]));
        let ky = faer::Mat::from_fn(n, n, |i, j| kk[(i, j)] + if i == j { 1.0 } else { 0.0 });
        use faer::linalg::solvers::Solve;
        let mean = y.iter().sum::<f64>() / n as f64;
        let yv = faer::Mat::from_fn(n, 1, |i, _| y[i] - mean);
        let w = ky.partial_piv_lu().solve(&yv);
        let dense = &kk * &w;
        for i in 0..n {
            assert!((fast[i] - (dense[(i, 0)] + mean)).abs() < 1e-5, "{i}: {} vs {}", fast[i], dense[(i, 0)] + mean);
        }
        // The posterior variance (σ² = 1): K − K (K + I)⁻¹ K, against the RTS smoother's.
        let (_, var) = smooth_with_variance(&t, &y, lambda);
        let kinv_k = ky.partial_piv_lu().solve(&kk);
        for i in 0..n {
            let post = kk[(i, i)] - (0..n).map(|j| kk[(i, j)] * kinv_k[(j, i)]).sum::<f64>();
            assert!((var[i] - post).abs() < 1e-4 * post.max(1e-3), "{i}: variance {} vs dense {post}", var[i]);
            assert!(var[i] > 0.0 && var[i] < 1.0, "{i}: the posterior variance is below the noise variance: {}", var[i]);
        }
    }

    /// The posterior std is calibrated: the standardised errors against the truth have a mean
    /// square near 1 (between 0.5 and 2 over seeds), and it is smaller than σ.
    #[test]
    fn the_posterior_std_covers_the_error() {
        for (seed, sigma) in [(5u64, 0.05), (6, 0.2)] {
            let (t, y, truth) = signal(1500, sigma, seed);
            let f = fit(&t, &y, 1e-3).unwrap();
            assert_eq!(f.smoothed_std.len(), t.len());
            let z2 = (0..t.len()).map(|k| ((f.smoothed[k] - truth[k]) / f.smoothed_std[k]).powi(2)).sum::<f64>() / t.len() as f64;
            assert!(z2 > 0.5 && z2 < 2.0, "seed {seed}: mean squared standardised error {z2}");
            assert!(f.smoothed_std.iter().all(|s| *s > 0.0 && *s < f.sigma), "seed {seed}: std within (0, σ)");
        }
    }

    #[test]
    fn maximum_likelihood_recovers_sigma_and_beats_the_raw_data() {
        for (seed, sigma) in [(1u64, 0.05), (2, 0.1), (3, 0.3)] {
            let (t, y, truth) = signal(1200, sigma, seed);
            let f = fit(&t, &y, 1e-3).unwrap();
            assert!((f.sigma / sigma - 1.0).abs() < 0.1, "seed {seed}: sigma {} vs {sigma}", f.sigma);
            let (raw, sm) = (rmse(&y, &truth), rmse(&f.smoothed, &truth));
            assert!(sm < 0.6 * raw, "seed {seed}: smoothed {sm} vs raw {raw}");
            let o = oracle(&t, &y, &truth).unwrap();
            let or = rmse(&o.smoothed, &truth);
            assert!(or <= sm * (1.0 + 1e-9), "the oracle is at least as good: {or} vs {sm}");
            assert!(sm < 1.3 * or, "ML within 30 % of the oracle: {sm} vs {or}");
        }
    }

    #[test]
    fn noise_free_data_are_reproduced_and_gaps_filled() {
        let (t, mut y, truth) = signal(400, 0.0, 4);
        y[100] = f64::NAN;
        let f = fit(&t, &y, 1e-3).unwrap();
        assert!((f.sigma - 1e-3).abs() < 1e-12, "sigma at its floor: {}", f.sigma);
        for k in 0..t.len() {
            assert!((f.smoothed[k] - truth[k]).abs() < 2e-3, "{k}: {} vs {}", f.smoothed[k], truth[k]);
        }
    }

    #[test]
    fn bad_input_names_the_field() {
        assert_eq!(fit(&[0.0, 1.0], &[1.0], 1e-3).unwrap_err().field(), "y");
        assert_eq!(fit(&[0.0, 1.0, 1.0, 2.0, 3.0], &[1.0; 5], 1e-3).unwrap_err().field(), "t");
        assert_eq!(fit(&[0.0, 1.0, 2.0, 3.0, 4.0], &[1.0; 5], 0.0).unwrap_err().field(), "sigma_floor");
    }
}
