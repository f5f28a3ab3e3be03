//! The whole SDP-GD pipeline for one problem: rows, warm start, GD, posterior, stacking.

use std::time::Instant;

use faer::Mat;
use rayon::prelude::*;

use crate::control::{Control, Stage};
use crate::cost::CostModel;
use crate::error::EstimatorError;
use crate::problem::Problem;
use crate::result::{Estimate, Solution, StartOutcome, Timings};
use crate::settings::{NoiseScaleMode, RowMode, SdpSettings, SolveSettings, WarmStart};

/// Solve `problem` with SDP-GD: each output row on its own (in parallel) and stacked, or all
/// rows jointly, as `settings.rows` says. `on_part` is called with each row's estimate as soon
/// as it is done (from the worker thread that made it).
pub fn solve(
    problem: &Problem,
    settings: &SolveSettings,
    ctl: &Control,
    on_part: &(dyn Fn(&Estimate) + Sync),
) -> Result<Solution, EstimatorError> {
    settings.validate()?;
    problem.validate()?;
    let start = Instant::now();
    let ctl = match settings.time_limit_s {
        Some(t) => {
            let d = start + std::time::Duration::from_secs_f64(t);
            Control { deadline: Some(ctl.deadline.map_or(d, |e| e.min(d))), ..ctl.clone() }
        }
        None => ctl.clone(),
    };
    let parts: Vec<Estimate> = match settings.rows {
        RowMode::Joint => {
            let e = solve_part(problem, (0..problem.n_y()).collect(), settings, &ctl)?;
            on_part(&e);
            vec![e]
        }
        RowMode::Separate if problem.n_y() == 1 => {
            let e = solve_part(problem, vec![0], settings, &ctl.for_row(0))?;
            on_part(&e);
            vec![e]
        }
        RowMode::Separate => (0..problem.n_y())
            .into_par_iter()
            .map(|i| {
                let row = problem.row(i);
                let e = solve_part(&row, vec![i], settings, &ctl.for_row(i))?;
                on_part(&e);
                Ok(e)
            })
            .collect::<Result<Vec<_>, EstimatorError>>()?,
    };
    Ok(stack(problem, parts, start))
}

/// Solve one (row or joint) problem. `rows` says which rows of the original problem it covers.
pub fn solve_part(
    problem: &Problem,
    rows: Vec<usize>,
    settings: &SolveSettings,
    ctl: &Control,
) -> Result<Estimate, EstimatorError> {
    let t0 = Instant::now();
    let (owned, noise_scale) = match settings.noise_scale {
        NoiseScaleMode::AsGiven => (None, None),
        NoiseScaleMode::Evidence => {
            let (p, s) = crate::noise_scale::choose(problem, settings, ctl)?;
            (Some(p), Some(s))
        }
    };
    let problem = owned.as_ref().unwrap_or(problem);
    let model = CostModel::new(problem)?;
    let candidates: Vec<WarmStart> = match &settings.warm_start {
        WarmStart::MultiStart { sdp_batch_size } => vec![
            match sdp_batch_size {
                Some(b) => WarmStart::SdpBatched { batch_size: *b },
                None => WarmStart::SdpFullHorizon,
            },
            WarmStart::Smoother,
            WarmStart::PriorMean,
        ],
        other => vec![other.clone()],
    };
    let mut starts = Vec::with_capacity(candidates.len());
    let mut best: Option<(crate::gd::GdOutcome, Option<crate::result::SdpReport>, String)> = None;
    let (mut t_warm, mut t_gd) = (0.0, 0.0);
    for start in &candidates {
        let t1 = Instant::now();
        let (z0, sdp, warm_name) = warm_start(problem, start, &settings.sdp, ctl)?;
        let warm_s = t1.elapsed().as_secs_f64();
        if ctl.cancelled() {
            return Err(EstimatorError::Cancelled);
        }
        let t1 = Instant::now();
        let gd = crate::gd::minimize_model(&model, z0, &settings.gd, ctl)?;
        let gd_s = t1.elapsed().as_secs_f64();
        (t_warm, t_gd) = (t_warm + warm_s, t_gd + gd_s);
        starts.push(StartOutcome {
            warm_start: warm_name.clone(),
            cost_warm_start: gd.cost_start,
            cost: gd.cost,
            iterations: gd.iterations,
            warm_start_s: warm_s,
            gd_s,
        });
        // keep the lowest final J; the first candidate (the SDP) on ties
        if best.as_ref().is_none_or(|(b, _, _)| gd.cost < b.cost) {
            best = Some((gd, sdp, warm_name));
        }
    }
    let (gd, sdp, warm_name) = best.expect("at least one warm start");
    let cost_terms = model.terms(&gd.z).ok_or_else(|| EstimatorError::Numerical {
        stage: "gd".into(),
        reason: "Σ_y(θ) is not positive definite at the final point".into(),
    })?;
    let t2 = Instant::now();
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let n_theta = problem.n_theta();
    let theta = Mat::from_fn(n_t, n_theta, |k, a| gd.z[k * n_theta + a]);
    let bias: Vec<f64> = if problem.estimate_bias { gd.z[n_t * n_theta..].to_vec() } else { vec![0.0; n_y] };
    let apply = |x: &Mat<f64>| {
        Mat::from_fn(n_t, n_y, |k, i| {
            let mut s = bias[i];
            for j in 0..n_x {
                s += theta[(k, i * n_x + j)] * x[(k, j)];
            }
            s
        })
    };
    let predicted = apply(&problem.nominal_state);
    let smoothed = match crate::posterior::smoothed_states(problem, &gd.z) {
        Some((mean, _)) => apply(&mean),
        None => predicted.clone(),
    };
    let (predicted_std, smoothed_std, theta_std, posterior_note) = if settings.posterior {
        if ctl.cancelled() {
            return Err(EstimatorError::Cancelled);
        }
        ctl.report(Stage::Posterior, 0, gd.cost);
        match crate::posterior::laplace(problem, &gd.z) {
            Ok(p) => (Some(p.predicted_std), Some(p.smoothed_std), Some(p.theta_std), None),
            Err(reason) => (None, None, None, Some(reason)),
        }
    } else {
        (None, None, None, Some("not requested".into()))
    };
    let t_post = t2.elapsed().as_secs_f64();
    Ok(Estimate {
        rows,
        theta,
        bias,
        predicted,
        smoothed,
        predicted_std,
        smoothed_std,
        theta_std,
        posterior_note,
        cost_warm_start: gd.cost_start,
        cost: gd.cost,
        cost_terms,
        warm_start: warm_name,
        sdp,
        evaluator: gd.evaluator,
        iterations: gd.iterations,
        stop_reason: gd.stop_reason,
        gradient_norm: gd.gradient_norm,
        timings: Timings { warm_start_s: t_warm, gd_s: t_gd, posterior_s: t_post, total_s: t0.elapsed().as_secs_f64() },
        noise_scale,
        starts,
    })
}

type WarmStartOutcome = (Vec<f64>, Option<crate::result::SdpReport>, String);

/// The starting point z0 of GD for one (single) warm start.
fn warm_start(problem: &Problem, start: &WarmStart, sdp: &SdpSettings, ctl: &Control) -> Result<WarmStartOutcome, EstimatorError> {
    let n = problem.n_decision();
    let prior_mean = || {
        let mut z = problem.prior.mean_vector();
        z.resize(n, 0.0);
        z
    };
    Ok(match start {
        WarmStart::SdpFullHorizon => {
            let o = crate::sdp::warm_start(problem, None, sdp, ctl)?;
            (o.z, Some(o.report), "sdp_full_horizon".into())
        }
        WarmStart::SdpBatched { batch_size } => {
            let o = crate::sdp::warm_start(problem, Some(*batch_size), sdp, ctl)?;
            (o.z, Some(o.report), format!("sdp_batched({batch_size})"))
        }
        WarmStart::PriorMean => (prior_mean(), None, "prior_mean".into()),
        WarmStart::Smoother => (crate::smoother::dual_kalman_smoother(problem, ctl)?, None, "smoother".into()),
        WarmStart::Given { theta } => {
            if theta.len() != n && theta.len() != problem.n_t() * problem.n_theta() {
                return Err(crate::error::SettingsError {
                    field: "warm_start.theta".into(),
                    reason: format!("must have n_T·n_θ = {} (or {n} with bias) entries, found {}", problem.n_t() * problem.n_theta(), theta.len()),
                }
                .into());
            }
            let mut z = theta.clone();
            z.resize(n, 0.0);
            (z, None, "given".into())
        }
        WarmStart::MultiStart { .. } => unreachable!("a multi-start is expanded into its candidates by solve_part"),
    })
}

/// Stack per-row estimates into the full problem's shapes.
fn stack(problem: &Problem, parts: Vec<Estimate>, start: Instant) -> Solution {
    let (n_t, n_x, n_y) = (problem.n_t(), problem.n_x(), problem.n_y());
    let mut theta = Mat::zeros(n_t, n_y * n_x);
    let mut bias = vec![0.0; n_y];
    let mut predicted = Mat::zeros(n_t, n_y);
    let mut smoothed = Mat::zeros(n_t, n_y);
    let with_std = parts.iter().all(|p| p.predicted_std.is_some());
    let mut predicted_std = with_std.then(|| Mat::zeros(n_t, n_y));
    let mut smoothed_std = with_std.then(|| Mat::zeros(n_t, n_y));
    let mut timings = Timings::default();
    for part in &parts {
        for (local, &row) in part.rows.iter().enumerate() {
            bias[row] = part.bias[local];
            for k in 0..n_t {
                for j in 0..n_x {
                    theta[(k, row * n_x + j)] = part.theta[(k, local * n_x + j)];
                }
                predicted[(k, row)] = part.predicted[(k, local)];
                smoothed[(k, row)] = part.smoothed[(k, local)];
                if let (Some(ps), Some(p)) = (predicted_std.as_mut(), part.predicted_std.as_ref()) {
                    ps[(k, row)] = p[(k, local)];
                }
                if let (Some(ss), Some(s)) = (smoothed_std.as_mut(), part.smoothed_std.as_ref()) {
                    ss[(k, row)] = s[(k, local)];
                }
            }
        }
        timings.warm_start_s += part.timings.warm_start_s;
        timings.gd_s += part.timings.gd_s;
        timings.posterior_s += part.timings.posterior_s;
    }
    timings.total_s = start.elapsed().as_secs_f64();
    Solution {
        cost: parts.iter().map(|p| p.cost).sum(),
        cost_warm_start: parts.iter().map(|p| p.cost_warm_start).sum(),
        parts,
        theta,
        bias,
        predicted,
        smoothed,
        predicted_std,
        smoothed_std,
        timings,
    }
}
