//! SDP stage (method note §3): the convex surrogate of J, solved with Clarabel's PSD cones over
//! the whole horizon or per batch of consecutive steps, giving the warm start of the GD stage.
//!
//! ```text
//! minimise   tr(M S Mᵀ) − N + γ + β
//! s.t.  [ 10^p (S − Σ_v)   −C(θ) ;  −C(θ)ᵀ   10^{−p} Σ_x⁻¹ ] ⪰ 0        (⇔ S ⪰ Σ_y(θ))
//!       [ S   r ;  rᵀ   γ ] ⪰ 0,   r = y − C(θ) x̄ − b                    (⇔ γ ≥ rᵀ S⁻¹ r)
//!       β ≥ ‖L⁻¹(θ − μ_θ)‖²  (second-order cone, L Lᵀ = Σ_θ)
//! ```
//!
//! S is over the N observed scalar measurements (rows of y with NaN dropped). The redundant
//! `S ⪰ 1e−12·I` cone of the reference is dropped (the first LMI forces S ⪰ Σ_v), and the prior
//! LMI is the equivalent second-order cone. Σ_x⁻¹ is built structurally (block-diagonal for the
//! independent model, block-tridiagonal from 𝒜⁻¹ for the propagated one), the prior residual is
//! whitened with sparse first differences for the random-walk prior, and Clarabel's chordal
//! decomposition (on by default) exploits the resulting sparsity of the first LMI. For the
//! independent model with one observed output per step (the separate-rows case the service
//! runs) the first LMI is passed already decomposed, in an exactly equivalent split form (an
//! N × N PSD cone and one (n_x + 2)-dimensional second-order cone per measurement, see
//! `assemble.rs`), which made the thesis-size batched SDPs about 2.5× faster.
//!
//! Entry points: [`warm_start`] (what the pipeline calls), [`solve_full_horizon`] and
//! [`solve_batches`] (the solutions with S, γ, β, for diagnostics and tests), [`batch_problem`]
//! (the marginal model of one batch), [`estimate_memory_bytes`] (the memory model that guards
//! every solve) and [`single_threaded_blas`].
//!
//! Outcomes are statuses, not errors: an `AlmostSolved`, `MaxIterations`, `MaxTime`, … iterate is
//! returned with its status. Only a failure that leaves no usable iterate is
//! [`EstimatorError::SdpSetup`]; cancellation is [`EstimatorError::Cancelled`].

mod assemble;
mod memory;
mod reduced;
mod structure;

#[cfg(test)]
mod tests;

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use clarabel::solver::{DefaultInfo, DefaultSettings, DefaultSolver, IPSolver, SolverStatus};
use faer::Mat;
use rayon::prelude::*;

use crate::control::{Control, Stage};
use crate::error::{EstimatorError, SettingsError};
use crate::problem::Problem;
use crate::result::SdpReport;
use crate::settings::{SdpForm as Formulation, SdpSettings};

pub use memory::{MemoryEstimate, estimate_memory_bytes, largest_fitting_batch};

/// The SDP warm start.
#[derive(Clone, Debug, PartialEq)]
pub struct SdpOutcome {
    /// z = [θ; b] from the SDP (θ's of the batches concatenated).
    pub z: Vec<f64>,
    pub report: SdpReport,
}

/// The solution of one SDP (the full horizon of the problem it was given), with every
/// variable of the program.
#[derive(Clone, Debug, PartialEq)]
pub struct SdpSolution {
    /// θ, time-major (length n_T·n_θ, C_k row-major).
    pub theta: Vec<f64>,
    /// b (length n_y; zero for outputs without observations and when the bias is not estimated).
    pub bias: Vec<f64>,
    /// Whether each b_i was a variable of the program (estimated and observed at least once).
    pub bias_estimated: Vec<bool>,
    /// (k, i) of each observed scalar measurement; row a of `s_matrix` is `observed[a]`.
    pub observed: Vec<(usize, usize)>,
    /// S (N × N, symmetric).
    pub s_matrix: Mat<f64>,
    /// γ (≥ rᵀ S⁻¹ r at a solution).
    pub gamma: f64,
    /// β (≥ ‖L⁻¹(θ − μ_θ)‖² at a solution).
    pub beta: f64,
    /// tr(M S Mᵀ) − N + γ + β at the returned iterate.
    pub objective: f64,
    /// Clarabel's status, as text (`Solved`, `AlmostSolved`, `MaxIterations`, `MaxTime`, …).
    /// `MaxTime` with zero iterations and θ = prior mean marks a batch that was not started
    /// because the deadline had passed.
    pub status: String,
    /// Interior-point iterations.
    pub iterations: u32,
    /// Clarabel's solve time (setup excluded), seconds.
    pub solve_time_s: f64,
    /// Wall time including assembly and Clarabel's setup (chordal decomposition, symbolic
    /// factorisation), seconds.
    pub wall_time_s: f64,
}

/// Per-solve options that are not user settings.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RunOptions {
    /// Clarabel's `max_threads` (faer's sparse LDL): 1 = sequential.
    pub max_threads: u32,
    /// Report progress per interior-point iteration.
    pub report_iterations: bool,
    /// The smallest exact form allowed.
    pub formulation: Formulation,
    /// Return S (N × N) in the solution; the warm start does not need it.
    pub keep_s: bool,
}

unsafe extern "C" {
    /// OpenBLAS' runtime thread-count setter (the library is linked by `build.rs`).
    fn openblas_set_num_threads(num_threads: std::ffi::c_int);
}

static BLAS_ONCE: std::sync::Once = std::sync::Once::new();

/// Make OpenBLAS single-threaded (once per process).
///
/// Clarabel's PSD cones call BLAS/LAPACK on small dense blocks; OpenBLAS' own threads on top of
/// our parallel batches (and the row-parallel pipeline) oversubscribe the cores and made such
/// solves many times slower. The `OPENBLAS_NUM_THREADS` environment variable is read only when
/// the library is loaded, i.e. before `main` for a dynamically linked OpenBLAS, so setting it from
/// Rust is too late (and `set_var` is unsound with threads running): the equivalent runtime call
/// `openblas_set_num_threads(1)` is made here instead, before the first Clarabel solver is built.
/// A deployment may also export `OPENBLAS_NUM_THREADS=1` in the environment (the Dockerfile).
pub fn single_threaded_blas() {
    BLAS_ONCE.call_once(|| {
        // SAFETY: a plain C call with an integer argument; OpenBLAS is linked (build.rs) and the
        // function only stores the thread count for subsequent calls.
        unsafe { openblas_set_num_threads(1) }
    });
}

/// Check the settings this stage uses (the pipeline checks them too; direct callers may not).
fn check_settings(batch_size: Option<usize>, settings: &SdpSettings) -> Result<(), SettingsError> {
    if batch_size == Some(0) {
        return Err(SettingsError::new("warm_start.batch_size", "must be at least 1"));
    }
    if settings.max_iter == 0 {
        return Err(SettingsError::new("sdp.max_iter", "must be at least 1"));
    }
    for (name, v) in [
        ("sdp.tol_gap_abs", settings.tol_gap_abs),
        ("sdp.tol_gap_rel", settings.tol_gap_rel),
        ("sdp.tol_feas", settings.tol_feas),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(SettingsError::new(name, "must be a positive finite number"));
        }
    }
    if settings.memory_budget_bytes == 0 {
        return Err(SettingsError::new("sdp.memory_budget_bytes", "must be positive"));
    }
    Ok(())
}

/// How bad a status is (for "the worst batch status").
fn severity(status: &str) -> u8 {
    match status {
        "Solved" => 0,
        "AlmostSolved" => 1,
        "MaxIterations" => 2,
        "MaxTime" => 3,
        "InsufficientProgress" => 4,
        "NumericalError" => 5,
        _ => 6,
    }
}

/// What Clarabel returned, with the wall time since the solve began.
struct RawSolution {
    x: Vec<f64>,
    status: String,
    iterations: u32,
    solve_time_s: f64,
}

/// One Clarabel solver kept for the next program of the same structure (the same sparsity
/// pattern of A, the same cones, no P): the batches of a batched reduced SDP differ only in
/// their numbers, so Clarabel's setup (equilibration, KKT assembly, ordering and symbolic
/// factorisation) is done once and the data updated in place (`update_q/A/b`) for the next
/// batch. The equilibration is the first program's, so a reused solve takes a slightly
/// different path to the same optimum; which programs share a solver is fixed by the batch
/// plan (see `batches_with`), never by the thread schedule, so results stay reproducible.
#[derive(Default)]
pub(crate) struct SolverCache {
    cached: Option<CachedSolver>,
    /// Solves that reused the cached solver (tests).
    pub reuses: usize,
}

struct CachedSolver {
    colptr: Vec<usize>,
    rowval: Vec<usize>,
    n_rows: usize,
    cones: Vec<clarabel::solver::SupportedConeT<f64>>,
    solver: DefaultSolver<f64>,
}

impl CachedSolver {
    fn fits(&self, a: &clarabel::algebra::CscMatrix<f64>, cones: &[clarabel::solver::SupportedConeT<f64>]) -> bool {
        self.n_rows == a.m && self.colptr == a.colptr && self.rowval == a.rowval && self.cones == cones
    }
}

/// Whether a program may share a solver: only second-order and nonnegative cones (PSD cones
/// are chordally decomposed, after which Clarabel refuses data updates).
fn reusable(cones: &[clarabel::solver::SupportedConeT<f64>]) -> bool {
    use clarabel::solver::SupportedConeT::*;
    cones.iter().all(|c| matches!(c, SecondOrderConeT(_) | NonnegativeConeT(_) | ZeroConeT(_)))
}

fn clarabel_settings(settings: &SdpSettings, ctl: &Control, opts: RunOptions) -> DefaultSettings<f64> {
    let mut cs = DefaultSettings::<f64>::default();
    cs.verbose = false;
    cs.max_iter = settings.max_iter;
    cs.tol_gap_abs = settings.tol_gap_abs;
    cs.tol_gap_rel = settings.tol_gap_rel;
    cs.tol_feas = settings.tol_feas;
    cs.max_threads = opts.max_threads;
    cs.time_limit = ctl.remaining_s().unwrap_or(f64::INFINITY);
    cs.chordal_decomposition_enable = true;
    cs
}

/// Run Clarabel on one conic program; `cost_offset` is added to its objective for progress.
/// With a `cache`, a solver of the same structure is reused (and this one kept for the next).
#[allow(non_snake_case, clippy::too_many_arguments)]
fn run_clarabel(
    P: &clarabel::algebra::CscMatrix<f64>,
    q: &[f64],
    A: &clarabel::algebra::CscMatrix<f64>,
    b: &[f64],
    cones: &[clarabel::solver::SupportedConeT<f64>],
    cost_offset: f64,
    settings: &SdpSettings,
    ctl: &Control,
    opts: RunOptions,
    cache: Option<&mut SolverCache>,
) -> Result<RawSolution, EstimatorError> {
    let mut cs = clarabel_settings(settings, ctl, opts);
    let rejected = |e: String| EstimatorError::SdpSetup(format!("Clarabel rejected the problem: {e}"));
    match cache {
        Some(cache) if P.nnz() == 0 && reusable(cones) => {
            // no presolve (it would change the structure and forbid updates)
            cs.presolve_enable = false;
            let hit = match &mut cache.cached {
                Some(c) if c.fits(A, cones) => {
                    let updated = c.solver.update_q(&q.to_vec()).and_then(|_| c.solver.update_A(&A.nzval)).and_then(|_| c.solver.update_b(&b.to_vec()));
                    updated.is_ok() && c.solver.update_settings(cs.clone()).is_ok()
                }
                _ => false,
            };
            if hit {
                cache.reuses += 1;
            } else {
                let solver = DefaultSolver::new(P, q, A, b, cones, cs).map_err(|e| rejected(e.to_string()))?;
                cache.cached = Some(CachedSolver { colptr: A.colptr.clone(), rowval: A.rowval.clone(), n_rows: A.m, cones: cones.to_vec(), solver });
            }
            let c = cache.cached.as_mut().expect("just filled");
            solve_with(&mut c.solver, cost_offset, ctl, opts)
        }
        _ => {
            let mut solver = DefaultSolver::new(P, q, A, b, cones, cs).map_err(|e| rejected(e.to_string()))?;
            solve_with(&mut solver, cost_offset, ctl, opts)
        }
    }
}

/// Solve with a set-up solver (cancellation through the termination callback; progress per
/// interior-point iteration when `opts.report_iterations`).
fn solve_with(solver: &mut DefaultSolver<f64>, cost_offset: f64, ctl: &Control, opts: RunOptions) -> Result<RawSolution, EstimatorError> {
    let cancel = ctl.cancel.clone();
    if opts.report_iterations {
        let (tx, rx) = std::sync::mpsc::channel::<(u32, f64)>();
        solver.set_termination_callback(move |info: &DefaultInfo<f64>| {
            let _ = tx.send((info.iterations, info.cost_primal));
            cancel.is_cancelled()
        });
        std::thread::scope(|scope| {
            scope.spawn(|| {
                for (it, cost) in rx {
                    ctl.report(Stage::Sdp, it as usize, cost + cost_offset);
                }
            });
            solver.solve();
            // drops the sender, which ends the reporting thread
            solver.unset_termination_callback();
        });
    } else {
        solver.set_termination_callback(move |_: &DefaultInfo<f64>| cancel.is_cancelled());
        solver.solve();
        solver.unset_termination_callback();
    }

    let sol = &solver.solution;
    if sol.status == SolverStatus::CallbackTerminated {
        return Err(EstimatorError::Cancelled);
    }
    Ok(RawSolution { x: sol.x.clone(), status: sol.status.to_string(), iterations: sol.iterations, solve_time_s: sol.solve_time })
}

/// θ and b from the solver's x (θ first, b at `bias_var`); an error if the iterate is unusable.
fn theta_and_bias(raw: &RawSolution, n_theta_total: usize, bias_var: &[Option<usize>]) -> Result<(Vec<f64>, Vec<f64>), EstimatorError> {
    let theta = raw.x[..n_theta_total].to_vec();
    let mut bias = vec![0.0; bias_var.len()];
    for (i, v) in bias_var.iter().enumerate() {
        if let Some(j) = v {
            bias[i] = raw.x[*j];
        }
    }
    if theta.iter().chain(bias.iter()).any(|v| !v.is_finite()) {
        return Err(EstimatorError::SdpSetup(format!(
            "Clarabel stopped with status {} after {} iterations and no usable iterate",
            raw.status, raw.iterations
        )));
    }
    Ok((theta, bias))
}

/// Solve one SDP over the whole horizon of `problem` (no memory check: see
/// [`solve_full_horizon`]), in the smallest exact form `opts.formulation` allows.
pub(crate) fn solve_one(problem: &Problem, settings: &SdpSettings, ctl: &Control, opts: RunOptions) -> Result<SdpSolution, EstimatorError> {
    solve_one_cached(problem, settings, ctl, opts, None)
}

/// [`solve_one`], reusing a Clarabel solver from `cache` where the program's structure allows
/// (the reduced form's second-order cones).
pub(crate) fn solve_one_cached(
    problem: &Problem,
    settings: &SdpSettings,
    ctl: &Control,
    opts: RunOptions,
    cache: Option<&mut SolverCache>,
) -> Result<SdpSolution, EstimatorError> {
    let t0 = Instant::now();
    if ctl.cancelled() {
        return Err(EstimatorError::Cancelled);
    }
    single_threaded_blas();
    if opts.formulation == Formulation::Reduced && reduced::applies(problem) {
        return solve_reduced(problem, settings, ctl, opts, t0, cache);
    }
    let conic = assemble::assemble_with(problem, opts.formulation != Formulation::Whole)?;
    let layout = &conic.layout;
    let n_obs = layout.n_obs();
    let raw = run_clarabel(&conic.P, &conic.q, &conic.A, &conic.b, &conic.cones, -(n_obs as f64), settings, ctl, opts, None)?;
    let (theta, bias) = theta_and_bias(&raw, layout.n_theta_total(), &layout.bias_var)?;
    let x = &raw.x;
    let s_matrix = if opts.keep_s {
        assemble::packed_to_sym(&x[layout.s_offset..layout.s_offset + assemble::tri(n_obs)], n_obs)
    } else {
        Mat::zeros(0, 0)
    };
    let objective = conic.q.iter().zip(x.iter()).map(|(a, b)| a * b).sum::<f64>() - n_obs as f64;
    Ok(SdpSolution {
        theta,
        bias,
        bias_estimated: layout.bias_var.iter().map(|v| v.is_some()).collect(),
        observed: layout.observed.clone(),
        s_matrix,
        gamma: x[layout.gamma],
        beta: x[layout.beta],
        objective,
        status: raw.status,
        iterations: raw.iterations,
        solve_time_s: raw.solve_time_s,
        wall_time_s: t0.elapsed().as_secs_f64(),
    })
}

/// [`solve_one`] in the reduced form (S eliminated, see `reduced.rs`); S and γ are recovered
/// from the solution, and the objective is evaluated at the recovered point.
fn solve_reduced(
    problem: &Problem,
    settings: &SdpSettings,
    ctl: &Control,
    opts: RunOptions,
    t0: Instant,
    cache: Option<&mut SolverCache>,
) -> Result<SdpSolution, EstimatorError> {
    let conic = reduced::assemble(problem)?;
    let layout = &conic.layout;
    let raw = run_clarabel(&conic.P, &conic.q, &conic.A, &conic.b, &conic.cones, conic.constant, settings, ctl, opts, cache)?;
    let (theta, bias) = theta_and_bias(&raw, layout.n_t * layout.n_x * layout.n_y, &layout.bias_var)?;
    let rec = reduced::recover(problem, layout, &raw.x, &theta, &bias);
    let beta = raw.x[layout.beta];
    let objective = rec.trace() - layout.observed.len() as f64 + rec.gamma + beta;
    Ok(SdpSolution {
        s_matrix: if opts.keep_s { rec.s_matrix() } else { Mat::zeros(0, 0) },
        theta,
        bias,
        bias_estimated: layout.bias_var.iter().map(|v| v.is_some()).collect(),
        observed: layout.observed.clone(),
        gamma: rec.gamma,
        beta,
        objective,
        status: raw.status,
        iterations: raw.iterations,
        solve_time_s: raw.solve_time_s,
        wall_time_s: t0.elapsed().as_secs_f64(),
    })
}

/// Refuse a solve whose estimated memory exceeds the budget.
fn check_memory(problem: &Problem, batch_size: Option<usize>, settings: &SdpSettings) -> Result<(), EstimatorError> {
    let est = memory::estimate_for_form(problem, batch_size, settings.parallel_batches, settings.form);
    if est.bytes > settings.memory_budget_bytes {
        let steps = batch_size.unwrap_or(problem.n_t()).min(problem.n_t());
        return Err(EstimatorError::SdpTooLarge {
            steps,
            estimated_bytes: est.bytes,
            budget_bytes: settings.memory_budget_bytes,
            suggested_batch_size: memory::largest_fitting_batch_for_form(
                problem,
                settings.memory_budget_bytes,
                settings.parallel_batches,
                settings.form,
            ),
        });
    }
    Ok(())
}

/// Solve the SDP over the whole horizon and return every variable. Checks the settings, the
/// problem and the memory budget first. Progress: one event per interior-point iteration.
pub fn solve_full_horizon(problem: &Problem, settings: &SdpSettings, ctl: &Control) -> Result<SdpSolution, EstimatorError> {
    full_horizon_with(problem, settings, ctl, true)
}

fn full_horizon_with(problem: &Problem, settings: &SdpSettings, ctl: &Control, keep_s: bool) -> Result<SdpSolution, EstimatorError> {
    check_settings(None, settings)?;
    problem.validate()?;
    check_memory(problem, None, settings)?;
    let opts = RunOptions { max_threads: 0, report_iterations: true, formulation: settings.form, keep_s };
    solve_one(problem, settings, ctl, opts)
}

/// The marginal model of steps `start .. start + len` of `problem` (the batch's own SDP is the
/// full-horizon SDP of this problem): measurements, nominal state, Σ_v blocks, independent Σ_x
/// blocks, transitions and step covariances sliced; propagated model: initial covariance =
/// Cov(δx_start); random-walk prior: mean sliced and initial covariance
/// Cov(θ_start) = Σ_θ0 + Σ_{j<start} Σ_η,j; dense covariances and matrix scale: sub-matrices.
///
/// Costs O(start) for the propagated model and random-walk prior (the batched solver computes
/// all batch starts in one pass instead). Panics if the range is empty or out of the horizon.
pub fn batch_problem(problem: &Problem, start: usize, len: usize) -> Problem {
    assert!(len >= 1 && start + len <= problem.n_t(), "batch {start}..{} outside the horizon", start + len);
    let plan = structure::BatchPlan::new_range(problem, start, len);
    plan.problem(problem, 0)
}

/// Solve the SDP on consecutive batches of `batch_size` steps (the last one shorter) and return
/// each batch's solution, in time order. Batches run in parallel (rayon, each batch sequential
/// inside) when `settings.parallel_batches`; the results do not depend on it. Checks the
/// settings, the problem and the memory budget first. Progress: one event per batch done
/// (iteration = batches done, cost = sum of their objectives).
///
/// A batch that has not started when the deadline passes is not solved: it gets θ = its prior
/// mean and status `MaxTime` with zero iterations.
pub fn solve_batches(
    problem: &Problem,
    batch_size: usize,
    settings: &SdpSettings,
    ctl: &Control,
) -> Result<Vec<SdpSolution>, EstimatorError> {
    batches_with(problem, batch_size, settings, ctl, true)
}

fn batches_with(
    problem: &Problem,
    batch_size: usize,
    settings: &SdpSettings,
    ctl: &Control,
    keep_s: bool,
) -> Result<Vec<SdpSolution>, EstimatorError> {
    check_settings(Some(batch_size), settings)?;
    problem.validate()?;
    check_memory(problem, Some(batch_size), settings)?;
    let plan = structure::BatchPlan::new(problem, batch_size);
    let done = AtomicUsize::new(0);
    let done_cost = Mutex::new(0.0f64);
    let opts = RunOptions { max_threads: 1, report_iterations: false, formulation: settings.form, keep_s };
    let run = |i: usize, cache: &mut SolverCache| -> Result<SdpSolution, EstimatorError> {
        if ctl.cancelled() {
            return Err(EstimatorError::Cancelled);
        }
        let sub = plan.problem(problem, i);
        let cache = if settings.reuse_solver { Some(cache) } else { None };
        let sol = if ctl.past_deadline() { not_started(&sub) } else { solve_one_cached(&sub, settings, ctl, opts, cache)? };
        let n = done.fetch_add(1, Ordering::SeqCst) + 1;
        let total = {
            let mut c = done_cost.lock().unwrap_or_else(|e| e.into_inner());
            if sol.objective.is_finite() {
                *c += sol.objective;
            }
            *c
        };
        ctl.report(Stage::Sdp, n, total);
        Ok(sol)
    };
    // Consecutive runs of `BATCHES_PER_SOLVER` batches share one Clarabel solver (one chunk, in
    // order, on one thread); chunks run in parallel. The chunking depends on the plan only, so
    // parallel and serial solves give the same bits.
    let chunks = plan.len().div_ceil(BATCHES_PER_SOLVER);
    let run_chunk = |c: usize| -> Result<Vec<SdpSolution>, EstimatorError> {
        let mut cache = SolverCache::default();
        (c * BATCHES_PER_SOLVER..((c + 1) * BATCHES_PER_SOLVER).min(plan.len())).map(|i| run(i, &mut cache)).collect()
    };
    let nested: Vec<Vec<SdpSolution>> = if settings.parallel_batches && chunks > 1 {
        (0..chunks).into_par_iter().map(run_chunk).collect::<Result<_, _>>()?
    } else {
        (0..chunks).map(run_chunk).collect::<Result<_, _>>()?
    };
    Ok(nested.into_iter().flatten().collect())
}

/// How many consecutive batches share one Clarabel solver (see [`SolverCache`]): enough that
/// the setup is paid once per several batches, few enough that a short horizon still splits
/// into parallel chunks.
const BATCHES_PER_SOLVER: usize = 4;

/// The placeholder of a batch skipped at the deadline: θ = prior mean, status `MaxTime`.
fn not_started(problem: &Problem) -> SdpSolution {
    let observed = assemble::observed_list(problem);
    let n = observed.len();
    SdpSolution {
        theta: problem.prior.mean_vector(),
        bias: vec![0.0; problem.n_y()],
        bias_estimated: vec![false; problem.n_y()],
        observed,
        s_matrix: Mat::zeros(n, n),
        gamma: f64::NAN,
        beta: f64::NAN,
        objective: f64::NAN,
        status: SolverStatus::MaxTime.to_string(),
        iterations: 0,
        solve_time_s: 0.0,
        wall_time_s: 0.0,
    }
}

/// Solve the SDP surrogate over the whole horizon (`batch_size = None`) or per batch of
/// `batch_size` steps (batches in parallel when `settings.parallel_batches`). Refuses with
/// `EstimatorError::SdpTooLarge` when the estimated memory exceeds the budget.
///
/// Batched: θ's concatenated in time order; the bias warm start is, per output, the mean of the
/// b's of the batches that estimated it; objective = sum, status = worst, iterations = sum.
pub fn warm_start(problem: &Problem, batch_size: Option<usize>, settings: &SdpSettings, ctl: &Control) -> Result<SdpOutcome, EstimatorError> {
    let t0 = Instant::now();
    let sols = match batch_size {
        None => vec![full_horizon_with(problem, settings, ctl, false)?],
        Some(b) => batches_with(problem, b, settings, ctl, false)?,
    };
    let n_y = problem.n_y();
    let mut z: Vec<f64> = Vec::with_capacity(problem.n_decision());
    for s in &sols {
        z.extend_from_slice(&s.theta);
    }
    if problem.estimate_bias {
        for i in 0..n_y {
            let (sum, cnt) = sols
                .iter()
                .filter(|s| s.bias_estimated[i])
                .fold((0.0, 0usize), |(a, n), s| (a + s.bias[i], n + 1));
            z.push(if cnt > 0 { sum / cnt as f64 } else { 0.0 });
        }
    }
    let worst = sols.iter().map(|s| s.status.as_str()).max_by_key(|s| severity(s)).unwrap_or("Solved").to_string();
    let report = SdpReport {
        status: worst,
        objective: sols.iter().map(|s| s.objective).filter(|v| v.is_finite()).sum(),
        iterations: sols.iter().map(|s| s.iterations).sum(),
        batch_size,
        batches: sols.len(),
        solve_time_s: t0.elapsed().as_secs_f64(),
    };
    Ok(SdpOutcome { z, report })
}
