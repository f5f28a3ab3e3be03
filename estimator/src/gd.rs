//! GD stage: quasi-Newton (L-BFGS, strong Wolfe) and Newton / trust region on the
//! block-tridiagonal Hessian.
//!
//! - **L-BFGS** (memory `lbfgs_memory`, two-loop recursion, initial scaling sᵀy/yᵀy) with the
//!   strong-Wolfe line search of Nocedal & Wright (Alg. 3.5 bracketing, Alg. 3.6 zoom with a
//!   safeguarded cubic interpolation). A trial point where J = +∞ (Σ_y not PD) counts as a
//!   failed sufficient-decrease test, so the step shrinks.
//! - **Newton / Levenberg–Marquardt** for the independent model with a random-walk prior:
//!   (H + λD) p = −∇J solved by the block-tridiagonal Cholesky of [`BlockHessian`] (the bias as
//!   a Schur-complement border), D Marquardt's scaling (per unknown the largest |H_ii| seen,
//!   Moré 1978), so λ damps every direction alike however far the curvatures are apart; the
//!   step is accepted when the ratio ρ of actual to predicted decrease exceeds 10⁻⁴, and λ
//!   follows Nielsen's update (λ·max(1/3, 1 − (2ρ−1)³) on success, λ·ν with ν doubling on
//!   failure or when H + λD is not PD). A small decrease stops it (`CostTolerance`) only after a
//!   nearly undamped step (λ ≤ 10⁻²). If it stalls away from a stationary point, L-BFGS
//!   continues from its best point (`method` is then "lbfgs").
//!
//! Both are monotone: the returned point never has a higher J than the warm start. No parallel
//! reductions, so the result is bit-for-bit reproducible.

use std::collections::VecDeque;

use crate::control::{Control, Stage};
use crate::cost::{BlockHessian, CostModel};
use crate::error::EstimatorError;
use crate::problem::Problem;
use crate::result::{Evaluator, StopReason};
use crate::settings::{GdMethod, GdSettings};

/// What the GD stage returns.
#[derive(Clone, Debug, PartialEq)]
pub struct GdOutcome {
    /// Final z = [θ; b].
    pub z: Vec<f64>,
    pub cost: f64,
    pub cost_start: f64,
    pub iterations: usize,
    pub stop_reason: StopReason,
    pub gradient_norm: f64,
    pub evaluator: Evaluator,
    /// "lbfgs" or "newton".
    pub method: &'static str,
}

/// Minimise J from `z0`. Reports `Stage::Gd` progress once per iteration, returns
/// `Err(Cancelled)` when cancelled, and stops with `StopReason::TimeLimit` at the deadline.
/// Never returns a point with a higher J than `z0`.
pub fn minimize(problem: &Problem, z0: Vec<f64>, settings: &GdSettings, ctl: &Control) -> Result<GdOutcome, EstimatorError> {
    let model = CostModel::new(problem)?;
    minimize_model(&model, z0, settings, ctl)
}

/// [`minimize`] with a prepared [`CostModel`] (reused across solves of the same problem).
pub fn minimize_model(model: &CostModel, z0: Vec<f64>, settings: &GdSettings, ctl: &Control) -> Result<GdOutcome, EstimatorError> {
    let n = model.n_decision();
    if z0.len() != n {
        return Err(EstimatorError::Numerical {
            stage: "gd".into(),
            reason: format!("the warm start has {} entries, expected n_decision = {n}", z0.len()),
        });
    }
    if let Some(i) = z0.iter().position(|v| !v.is_finite()) {
        return Err(EstimatorError::Numerical {
            stage: "gd".into(),
            reason: format!("the warm start has a non-finite entry at index {i}"),
        });
    }
    if ctl.cancelled() {
        return Err(EstimatorError::Cancelled);
    }
    let mut g = vec![0.0; n];
    let f0 = model.cost_grad(&z0, &mut g).ok_or_else(|| EstimatorError::Numerical {
        stage: "gd".into(),
        reason: "J is +∞ at the warm start: Σ_y(θ) is not positive definite there".into(),
    })?;
    let use_newton = match settings.method {
        GdMethod::Lbfgs => false,
        GdMethod::Auto | GdMethod::Newton => model.has_block_hessian(),
    };
    let start = State { x: z0, f: f0, g };
    let mut out = if use_newton {
        let r = newton(model, start, settings, ctl, 0)?;
        if r.stop == StopReason::NoProgress && !grad_converged(&r.state, settings) && r.iterations < settings.max_iter {
            let iters = r.iterations;
            let l = lbfgs(model, r.state, settings, ctl, iters)?;
            finish(model, l, f0, "lbfgs")
        } else {
            finish(model, r, f0, "newton")
        }
    } else {
        let r = lbfgs(model, start, settings, ctl, 0)?;
        finish(model, r, f0, "lbfgs")
    };
    debug_assert!(out.cost <= out.cost_start);
    out.cost_start = f0;
    Ok(out)
}

struct State {
    x: Vec<f64>,
    f: f64,
    g: Vec<f64>,
}

struct Run {
    state: State,
    iterations: usize,
    stop: StopReason,
}

fn inf_norm(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn grad_converged(s: &State, settings: &GdSettings) -> bool {
    inf_norm(&s.g) <= settings.grad_tol * s.f.abs().max(1.0)
}

fn finish(model: &CostModel, r: Run, _f0: f64, method: &'static str) -> GdOutcome {
    GdOutcome {
        gradient_norm: inf_norm(&r.state.g),
        cost: r.state.f,
        cost_start: r.state.f,
        z: r.state.x,
        iterations: r.iterations,
        stop_reason: r.stop,
        evaluator: model.evaluator(),
        method,
    }
}

/// Checks done at the top of every iteration: convergence, iteration cap, cancellation, deadline.
fn check_stop(s: &State, iter: usize, settings: &GdSettings, ctl: &Control) -> Result<Option<StopReason>, EstimatorError> {
    if grad_converged(s, settings) {
        return Ok(Some(StopReason::GradientTolerance));
    }
    if iter >= settings.max_iter {
        return Ok(Some(StopReason::MaxIterations));
    }
    if ctl.cancelled() {
        return Err(EstimatorError::Cancelled);
    }
    if ctl.past_deadline() {
        return Ok(Some(StopReason::TimeLimit));
    }
    Ok(None)
}

// ---------------------------------------------------------------------------------------------
// L-BFGS with a strong-Wolfe line search.

fn lbfgs(model: &CostModel, mut s: State, settings: &GdSettings, ctl: &Control, iter0: usize) -> Result<Run, EstimatorError> {
    let n = s.x.len();
    let m = settings.lbfgs_memory.max(1);
    let mut hist: VecDeque<(Vec<f64>, Vec<f64>, f64)> = VecDeque::with_capacity(m);
    let mut d = vec![0.0; n];
    let mut alpha = vec![0.0; m];
    let mut ls = LineSearch::new(n);
    let mut iter = iter0;
    loop {
        if let Some(stop) = check_stop(&s, iter, settings, ctl)? {
            return Ok(Run { state: s, iterations: iter, stop });
        }
        // Two-loop recursion: d = −H g.
        for i in 0..n {
            d[i] = -s.g[i];
        }
        for (j, (sv, yv, rho)) in hist.iter().enumerate().rev() {
            let a = rho * dot(sv, &d);
            alpha[j] = a;
            for i in 0..n {
                d[i] -= a * yv[i];
            }
        }
        if let Some((sv, yv, _)) = hist.back() {
            let gamma = dot(sv, yv) / dot(yv, yv);
            for v in d.iter_mut() {
                *v *= gamma;
            }
        }
        for (j, (sv, yv, rho)) in hist.iter().enumerate() {
            let b = rho * dot(yv, &d);
            for i in 0..n {
                d[i] += (alpha[j] - b) * sv[i];
            }
        }
        let mut dphi0 = dot(&s.g, &d);
        if !(dphi0 < 0.0) || !dphi0.is_finite() {
            hist.clear();
            for i in 0..n {
                d[i] = -s.g[i];
            }
            dphi0 = dot(&s.g, &d);
        }
        let alpha0 = if hist.is_empty() { (1.0 / inf_norm(&s.g)).min(1.0) } else { 1.0 };
        iter += 1;
        match ls.search(model, &s, &d, dphi0, alpha0, settings) {
            Some(()) => {
                let (xn, fnew, gn) = (&ls.best_x, ls.best_f, &ls.best_g);
                let mut sv = vec![0.0; n];
                let mut yv = vec![0.0; n];
                for i in 0..n {
                    sv[i] = xn[i] - s.x[i];
                    yv[i] = gn[i] - s.g[i];
                }
                let sy = dot(&sv, &yv);
                if sy > 1e-12 * dot(&sv, &sv).sqrt() * dot(&yv, &yv).sqrt() && sy.is_finite() {
                    if hist.len() == m {
                        hist.pop_front();
                    }
                    hist.push_back((sv, yv, 1.0 / sy));
                }
                let decrease = s.f - fnew;
                s.x.copy_from_slice(xn);
                s.g.copy_from_slice(gn);
                s.f = fnew;
                ctl.report(Stage::Gd, iter, s.f);
                if decrease <= settings.cost_rel_tol * s.f.abs().max(1.0) && !grad_converged(&s, settings) {
                    return Ok(Run { state: s, iterations: iter, stop: StopReason::CostTolerance });
                }
            }
            None => {
                ctl.report(Stage::Gd, iter, s.f);
                if hist.is_empty() {
                    return Ok(Run { state: s, iterations: iter, stop: StopReason::NoProgress });
                }
                // Restart from steepest descent.
                hist.clear();
            }
        }
    }
}

/// Strong-Wolfe line search state (buffers reused across iterations).
struct LineSearch {
    xt: Vec<f64>,
    gt: Vec<f64>,
    best_x: Vec<f64>,
    best_g: Vec<f64>,
    best_f: f64,
}

/// One evaluated trial point of the line search.
#[derive(Clone, Copy)]
struct Trial {
    a: f64,
    f: f64,
    /// φ'(a); NaN when f is +∞.
    d: f64,
}

impl LineSearch {
    fn new(n: usize) -> LineSearch {
        LineSearch { xt: vec![0.0; n], gt: vec![0.0; n], best_x: vec![0.0; n], best_g: vec![0.0; n], best_f: f64::INFINITY }
    }

    fn eval(&mut self, model: &CostModel, s: &State, d: &[f64], a: f64) -> Trial {
        for i in 0..s.x.len() {
            self.xt[i] = s.x[i] + a * d[i];
        }
        match model.cost_grad(&self.xt, &mut self.gt) {
            Some(f) if f.is_finite() => Trial { a, f, d: dot(&self.gt, d) },
            _ => Trial { a, f: f64::INFINITY, d: f64::NAN },
        }
    }

    fn keep(&mut self, t: &Trial) {
        self.best_x.copy_from_slice(&self.xt);
        self.best_g.copy_from_slice(&self.gt);
        self.best_f = t.f;
    }

    /// Nocedal & Wright Alg. 3.5. On success the accepted point is in `best_*`. A point that
    /// only satisfies sufficient decrease is accepted when the strong-Wolfe search runs out of
    /// evaluations; `None` when no point with sufficient decrease was found.
    fn search(&mut self, model: &CostModel, s: &State, d: &[f64], dphi0: f64, alpha0: f64, st: &GdSettings) -> Option<()> {
        let (c1, c2) = (st.wolfe_c1, st.wolfe_c2);
        let f0 = s.f;
        let zero = Trial { a: 0.0, f: f0, d: dphi0 };
        let mut prev = zero;
        let mut a = alpha0;
        let mut have_armijo = false;
        self.best_f = f64::INFINITY;
        for i in 0..30 {
            let t = self.eval(model, s, d, a);
            if !(t.f <= f0 + c1 * a * dphi0) || (i > 0 && t.f >= prev.f) {
                return self.zoom(model, s, d, dphi0, prev, t, st, have_armijo);
            }
            if t.d.abs() <= -c2 * dphi0 {
                self.keep(&t);
                return Some(());
            }
            self.keep(&t);
            have_armijo = true;
            if t.d >= 0.0 {
                return self.zoom(model, s, d, dphi0, t, prev, st, have_armijo);
            }
            prev = t;
            a *= 2.0;
            if !a.is_finite() {
                break;
            }
        }
        have_armijo.then_some(())
    }

    /// Alg. 3.6: `lo` satisfies sufficient decrease (or is α = 0) and has the lowest φ so far;
    /// the interval between lo and hi contains strong-Wolfe points.
    #[allow(clippy::too_many_arguments)]
    fn zoom(
        &mut self,
        model: &CostModel,
        s: &State,
        d: &[f64],
        dphi0: f64,
        mut lo: Trial,
        mut hi: Trial,
        st: &GdSettings,
        mut have_armijo: bool,
    ) -> Option<()> {
        let (c1, c2) = (st.wolfe_c1, st.wolfe_c2);
        let f0 = s.f;
        // `best_*` holds lo's point whenever lo.a > 0 (set by the caller or below).
        for _ in 0..40 {
            let (a_min, a_max) = (lo.a.min(hi.a), lo.a.max(hi.a));
            let width = a_max - a_min;
            if width <= 1e-16 * a_max.max(1e-300) {
                break;
            }
            let a = interpolate(&lo, &hi).clamp(a_min + 0.1 * width, a_max - 0.1 * width);
            let t = self.eval(model, s, d, a);
            if !(t.f <= f0 + c1 * a * dphi0) || t.f >= lo.f {
                hi = t;
            } else {
                self.keep(&t);
                have_armijo = true;
                if t.d.abs() <= -c2 * dphi0 {
                    return Some(());
                }
                if t.d * (hi.a - lo.a) >= 0.0 {
                    hi = lo;
                }
                lo = t;
            }
        }
        (have_armijo && lo.a > 0.0 && self.best_f < f0).then_some(())
    }
}

/// Minimiser of the cubic interpolating φ and φ' at `a` and `b` (N&W eq. 3.59); the midpoint
/// when the data are not finite or the cubic has no minimiser.
fn interpolate(a: &Trial, b: &Trial) -> f64 {
    let mid = 0.5 * (a.a + b.a);
    if !(a.f.is_finite() && b.f.is_finite() && a.d.is_finite() && b.d.is_finite()) {
        return mid;
    }
    let d1 = a.d + b.d - 3.0 * (a.f - b.f) / (a.a - b.a);
    let disc = d1 * d1 - a.d * b.d;
    if !(disc >= 0.0) {
        return mid;
    }
    let d2 = (b.a - a.a).signum() * disc.sqrt();
    let den = b.d - a.d + 2.0 * d2;
    if den == 0.0 || !den.is_finite() {
        return mid;
    }
    let x = b.a - (b.a - a.a) * (b.d + d2 - d1) / den;
    if x.is_finite() { x } else { mid }
}

// ---------------------------------------------------------------------------------------------
// Newton / Levenberg–Marquardt on the block-tridiagonal Hessian.

/// Marquardt's scaling D of the damping H + λD: per unknown the largest |H_ii| seen so far
/// (Moré 1978), floored at 10⁻¹² of the largest so that an unknown without curvature is still
/// damped. With D = I (the unscaled λI) a Hessian whose diagonal spans many orders of magnitude
/// — the position rows at σ_v's floor, where x̄ grows along the track — has its weakly curved
/// directions damped by λ sized for the strongest, and Newton crawls.
fn update_scaling(h: &BlockHessian, d: &mut [f64]) {
    let (nb, b2, nth) = (h.nb, h.nb * h.nb, h.n_t * h.nb);
    for k in 0..h.n_t {
        for i in 0..nb {
            let v = h.diag[k * b2 + i * nb + i].abs();
            d[k * nb + i] = d[k * nb + i].max(v);
        }
    }
    for i in 0..h.ne {
        d[nth + i] = d[nth + i].max(h.corner[i * h.ne + i].abs());
    }
    let floor = 1e-12 * d.iter().fold(0.0f64, |m, &v| m.max(v)).max(1e-300);
    for v in d.iter_mut() {
        *v = v.max(floor);
    }
}

/// A step damped by at most λ = 10⁻² (relative to D) is taken as Newton's for the stopping test.
const NEAR_NEWTON: f64 = 1e-2;

fn newton(model: &CostModel, mut s: State, settings: &GdSettings, ctl: &Control, iter0: usize) -> Result<Run, EstimatorError> {
    let n = s.x.len();
    let Some(mut h) = model.block_hessian(&s.x) else {
        return Ok(Run { state: s, iterations: iter0, stop: StopReason::NoProgress });
    };
    let mut scaling = vec![0.0; n];
    update_scaling(&h, &mut scaling);
    // λ is relative to D: the step is the Newton step shortened by about 1/(1 + λ) in every
    // direction alike.
    let mut lambda = 1e-6;
    let (lambda_min, lambda_max) = (1e-15, 1e16);
    let mut nu = 2.0;
    let mut p = vec![0.0; n];
    let mut hp = vec![0.0; n];
    let mut xt = vec![0.0; n];
    let mut gt = vec![0.0; n];
    let mut iter = iter0;
    loop {
        if let Some(stop) = check_stop(&s, iter, settings, ctl)? {
            return Ok(Run { state: s, iterations: iter, stop });
        }
        iter += 1;
        let mut accepted = false;
        if let Some(fac) = h.factor_damped(lambda, Some(&scaling)) {
            for i in 0..n {
                p[i] = -s.g[i];
            }
            fac.solve(&mut p);
            h.matvec(&p, &mut hp);
            let pred = -(dot(&s.g, &p) + 0.5 * dot(&p, &hp));
            for i in 0..n {
                xt[i] = s.x[i] + p[i];
            }
            if pred > 0.0 && pred.is_finite() {
                if let Some(ft) = model.cost_grad(&xt, &mut gt) {
                    let actual = s.f - ft;
                    let rho = actual / pred;
                    if rho > 1e-4 && ft < s.f {
                        let lambda_step = lambda;
                        let new_h = model.block_hessian(&xt);
                        if let Some(nh) = new_h {
                            accepted = true;
                            h = nh;
                            update_scaling(&h, &mut scaling);
                            std::mem::swap(&mut s.x, &mut xt);
                            std::mem::swap(&mut s.g, &mut gt);
                            s.f = ft;
                            lambda = (lambda * (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3))).max(lambda_min);
                            nu = 2.0;
                            ctl.report(Stage::Gd, iter, s.f);
                            // A small decrease says J is flat only when the step was nearly
                            // Newton's: a heavily damped step is short whatever the gap.
                            if lambda_step <= NEAR_NEWTON && actual <= settings.cost_rel_tol * s.f.abs().max(1.0) && !grad_converged(&s, settings) {
                                return Ok(Run { state: s, iterations: iter, stop: StopReason::CostTolerance });
                            }
                        }
                    }
                }
            }
        }
        if !accepted {
            ctl.report(Stage::Gd, iter, s.f);
            lambda *= nu;
            nu *= 2.0;
            if lambda > lambda_max || !lambda.is_finite() {
                return Ok(Run { state: s, iterations: iter, stop: StopReason::NoProgress });
            }
        }
    }
}
