//! Automatic choice of the noise scales (method note §8).
//!
//! Factors α_x on Σ_x and α_v on Σ_v are chosen to maximise the Laplace approximation of the
//! evidence p(y | α). With J(θ) = −2 log p(y | θ) − N_obs log 2π + (θ−μ)ᵀΣ_θ⁻¹(θ−μ), the joint is
//!
//! ```text
//! −2 log p(y, θ | α) = J(θ) + N_obs log 2π + log det Σ_θ + n log 2π        (n = dim z)
//! ```
//!
//! and the Laplace approximation ∫ exp(−½F) dθ ≈ exp(−½F(θ̂)) (2π)^{n/2} det(½H)^{−1/2}, with
//! H = ∇²J(θ̂) (so ½H is the Hessian of −log p), gives
//!
//! ```text
//! −2 log p(y | α) ≈ J(θ̂) + N_obs log 2π + log det Σ_θ + log det(½ H).
//! ```
//!
//! The bias, when estimated, has a flat prior; it adds a constant (independent of α) to this
//! expression, so the choice is unaffected. The reported `log_evidence` is −½ of the right-hand
//! side.
//!
//! Search: bounded coordinate search over (log10 α_x, log10 α_v) ∈ [−6, 2]²: a first round of an
//! integer grid on each coordinate followed by a golden-section refinement in the bracket
//! around the best grid point, then a second golden-section round on each coordinate. Every
//! point is a full GD solve warm-started from the best estimate so far (the prior mean at
//! first) plus one Hessian. Stops early (keeping the best point so far) at the deadline, and
//! returns `Err(Cancelled)` when cancelled.

use crate::control::{Control, Stage};
use crate::cost::CostModel;
use crate::error::EstimatorError;
use crate::gd::minimize_model;
use crate::problem::{MeasurementNoise, Problem, StateCovariance};
use crate::result::NoiseScale;
use crate::settings::SolveSettings;

/// Bounds of the search over log10 α.
pub const LOG10_BOUNDS: (f64, f64) = (-6.0, 2.0);

/// The problem with Σ_x multiplied by `state_factor` and Σ_v by `measurement_factor`
/// (propagated model: Σ_x0 and every Σ_w,k scaled, which scales Σ_x = 𝒜 Σ_wx 𝒜ᵀ).
pub fn rescaled(problem: &Problem, state_factor: f64, measurement_factor: f64) -> Problem {
    let mut p = problem.clone();
    let sx = |m: &faer::Mat<f64>| faer::Scale(state_factor) * m;
    let sv = |m: &faer::Mat<f64>| faer::Scale(measurement_factor) * m;
    p.state_covariance = match &problem.state_covariance {
        StateCovariance::Independent { blocks } => StateCovariance::Independent { blocks: blocks.map(sx) },
        StateCovariance::Propagated { transition, initial, process_noise } => StateCovariance::Propagated {
            transition: transition.clone(),
            initial: sx(initial),
            process_noise: process_noise.map(sx),
        },
        StateCovariance::Dense(m) => StateCovariance::Dense(sx(m)),
    };
    p.measurement_noise = match &problem.measurement_noise {
        MeasurementNoise::Blocks(b) => MeasurementNoise::Blocks(b.map(sv)),
        MeasurementNoise::Dense(m) => MeasurementNoise::Dense(sv(m)),
    };
    p
}

/// −2 log p(y | α) by the Laplace approximation at the GD optimum of `problem` (already
/// rescaled), from the warm start `z0`. Returns the value (+∞ when the Hessian is not PD) and
/// the optimum.
pub fn neg2_log_evidence(
    problem: &Problem,
    z0: Vec<f64>,
    settings: &SolveSettings,
    ctl: &Control,
) -> Result<(f64, Vec<f64>), EstimatorError> {
    let model = CostModel::new(problem)?;
    let out = minimize_model(&model, z0, &settings.gd, ctl)?;
    let value = match crate::posterior::inverse_blocks(&model, &out.z) {
        Ok(inv) => {
            let n = model.n_decision() as f64;
            out.cost
                + problem.n_observed() as f64 * (2.0 * std::f64::consts::PI).ln()
                + model.prior_logdet()
                + inv.logdet
                - n * 2f64.ln()
        }
        Err(_) => f64::INFINITY,
    };
    Ok((value, out.z))
}

struct Search<'a> {
    problem: &'a Problem,
    settings: &'a SolveSettings,
    ctl: &'a Control<'a>,
    inner: Control<'a>,
    /// Evaluated points (log10 α_x, log10 α_v, value).
    seen: Vec<(f64, f64, f64)>,
    best: (f64, f64, f64),
    best_z: Vec<f64>,
    evaluations: usize,
    stopped: bool,
}

fn silent(_: &crate::control::ProgressEvent) {}

impl<'a> Search<'a> {
    fn eval(&mut self, lx: f64, lv: f64) -> Result<f64, EstimatorError> {
        if let Some(&(_, _, v)) = self.seen.iter().find(|&&(a, b, _)| a == lx && b == lv) {
            return Ok(v);
        }
        if self.ctl.cancelled() {
            return Err(EstimatorError::Cancelled);
        }
        if self.ctl.past_deadline() {
            self.stopped = true;
            return Ok(f64::INFINITY);
        }
        let p = rescaled(self.problem, 10f64.powf(lx), 10f64.powf(lv));
        let (v, z) = match neg2_log_evidence(&p, self.best_z.clone(), self.settings, &self.inner) {
            Ok(r) => r,
            Err(EstimatorError::Cancelled) => return Err(EstimatorError::Cancelled),
            Err(_) => (f64::INFINITY, Vec::new()),
        };
        let v = if v.is_finite() { v } else { f64::INFINITY };
        self.evaluations += 1;
        self.ctl.report(Stage::NoiseScale, self.evaluations, v);
        self.seen.push((lx, lv, v));
        if v < self.best.2 {
            self.best = (lx, lv, v);
            self.best_z = z;
        }
        Ok(v)
    }

    fn at(&mut self, coord: usize, t: f64) -> Result<f64, EstimatorError> {
        if coord == 0 { self.eval(t, self.best.1) } else { self.eval(self.best.0, t) }
    }

    /// Golden-section search of coordinate `coord` on [lo, hi] (the other coordinate at the best).
    fn golden(&mut self, coord: usize, lo: f64, hi: f64, tol: f64) -> Result<(), EstimatorError> {
        let r = (5f64.sqrt() - 1.0) / 2.0;
        let (mut a, mut b) = (lo, hi);
        let mut c = b - r * (b - a);
        let mut d = a + r * (b - a);
        let mut fc = self.at(coord, c)?;
        let mut fd = self.at(coord, d)?;
        while (b - a) > tol && !self.stopped {
            if fc <= fd {
                b = d;
                d = c;
                fd = fc;
                c = b - r * (b - a);
                fc = self.at(coord, c)?;
            } else {
                a = c;
                c = d;
                fc = fd;
                d = a + r * (b - a);
                fd = self.at(coord, d)?;
            }
        }
        Ok(())
    }
}

/// Choose factors for Σ_x and Σ_v maximising the Laplace evidence; returns the rescaled problem.
pub fn choose(problem: &Problem, settings: &SolveSettings, ctl: &Control) -> Result<(Problem, NoiseScale), EstimatorError> {
    let mut z0 = problem.prior.mean_vector();
    z0.resize(problem.n_decision(), 0.0);
    let inner = Control { progress: &silent, cancel: ctl.cancel.clone(), deadline: ctl.deadline, row: ctl.row };
    let mut s = Search {
        problem,
        settings,
        ctl,
        inner,
        seen: Vec::new(),
        best: (0.0, 0.0, f64::INFINITY),
        best_z: z0,
        evaluations: 0,
        stopped: false,
    };
    let (lo, hi) = LOG10_BOUNDS;
    s.eval(0.0, 0.0)?;
    for round in 0..2 {
        for coord in 0..2 {
            if s.stopped {
                break;
            }
            let width = if round == 0 {
                let mut t = lo;
                while t <= hi && !s.stopped {
                    s.at(coord, t)?;
                    t += 1.0;
                }
                1.0
            } else {
                0.5
            };
            let centre = if coord == 0 { s.best.0 } else { s.best.1 };
            s.golden(coord, (centre - width).max(lo), (centre + width).min(hi), 0.05)?;
        }
    }
    let (lx, lv, v) = s.best;
    if !v.is_finite() {
        return Err(EstimatorError::Numerical {
            stage: "noise_scale".into(),
            reason: "the Laplace evidence could not be evaluated at any noise scale (Hessian not positive definite or J = +∞)"
                .into(),
        });
    }
    let (ax, av) = (10f64.powf(lx), 10f64.powf(lv));
    Ok((rescaled(problem, ax, av), NoiseScale { state_factor: ax, measurement_factor: av, log_evidence: -0.5 * v }))
}
