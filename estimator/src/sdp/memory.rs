//! Memory model of the SDP solve, used to refuse a problem before building it.
//!
//! Clarabel's memory is dominated by the dense blocks of the PSD cones after chordal
//! decomposition: each cone of dimension n keeps a dense scaling matrix of size
//! (n(n+1)/2)², which also enters the KKT matrix and its factor. For this SDP the big cones are
//! the second LMI (N + 1) and the clique of the first LMI that holds S (N plus the states coupled
//! to it by the elimination: nothing for the independent model, about two steps of states for the
//! block-tridiagonal propagated model, everything for a dense Σ_x). The rest is linear in the
//! number of constraint rows and nonzeros.
//!
//! The coefficients were fitted to peak-RSS measurements of `examples/sdp_memory.rs` (VmHWM
//! minus the value before the solve) on the depth-like problem; see that example for the
//! procedure. Measured deltas (release, depth-like problem, n_x 6, n_y 1) against this model:
//! full horizon, independent, n_T = 10 / 30 / 60 / 100: 2.9 / 32.8 / 383 / 2 837 MB (model 3.7 /
//! 37.7 / 452 / 3 249 MB; n_T = 100 took 152 s on a loaded machine); propagated n_T = 20 / 40: 23.8 / 194.5 MB; batched (2 at once)
//! n_T = 10 000, b = 1 / 5 / 10: 15.8 / 6.5 / 6.5 MB (model 20.6 / 9.3 / 10.3 MB).

use crate::problem::{Prior, Problem, StateCovariance};
use crate::settings::SdpForm;

use super::assemble::tri;

/// Bytes per entry of the dense cone blocks, (n(n+1)/2)² summed over the two big cones.
const BYTES_PER_DENSE_ENTRY: f64 = 58.1;
/// Bytes per constraint row and per structural nonzero of the constraint matrix.
const BYTES_PER_ROW_OR_NONZERO: f64 = 267.0;
/// Constant part of one solve (solver structures, workspaces).
const BYTES_PER_SOLVE: f64 = 2.17e6;
/// The propagated model needed 2.1× the independent model's memory at the same size
/// (more fill in the KKT factor from the block-tridiagonal Σ_x⁻¹), measured for n_T = 20–40.
const PROPAGATED_FACTOR: f64 = 2.1;
/// Safety margin on the fitted model (the fit is within ±5 % for n_T ≥ 10, independent model).
const MARGIN: f64 = 1.1;
/// Per batch of a batched stage: its result, its marginal model and allocator overhead
/// (measured ≈ 1 kB per batch at n_T = 10 000, b = 1).
const BYTES_PER_BATCH: f64 = 1024.0;

/// The estimated memory of an SDP stage.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MemoryEstimate {
    /// Estimated peak bytes of the whole stage (concurrent batches included).
    pub bytes: u64,
    /// Estimated bytes of the largest single SDP.
    pub per_sdp_bytes: u64,
    /// How many SDPs are assumed to be in memory at once.
    pub concurrent: usize,
}

/// Estimated bytes of one SDP over `steps` steps with `n_obs` observed scalar measurements;
/// `reduced`: in the reduced form (`reduced.rs`: second-order cones only, no dense block).
fn one_sdp(problem: &Problem, steps: usize, n_obs: usize, reduced: bool) -> f64 {
    let n_x = problem.n_x();
    let n_theta = problem.n_theta();
    if reduced {
        let prior_nnz = match &problem.prior {
            Prior::RandomWalk { .. } => steps * n_theta * (n_theta + 1),
            Prior::Dense { .. } => tri(steps * n_theta),
        };
        // per measurement: the SOC(n_x + 2) of t_a with L_kᵀ c_a, the SOC(3) of u_a with r_a
        let rows_nnz = n_obs * (n_x + 2 + tri(n_x) + 3 + 7 + n_x) + 2 * steps * n_theta + prior_nnz;
        return MARGIN * (BYTES_PER_SOLVE + BYTES_PER_ROW_OR_NONZERO * rows_nnz as f64);
    }
    let (coupled, factor) = match &problem.state_covariance {
        StateCovariance::Independent { .. } => (0, 1.0),
        StateCovariance::Propagated { .. } => (0, PROPAGATED_FACTOR),
        // a dense Σ_x⁻¹ couples every state to S: one dense clique (not measured; conservative)
        StateCovariance::Dense(_) => (steps * n_x, 1.0),
    };
    let dense = if n_obs > 0 {
        let a = tri(n_obs + 1) as f64;
        let b = tri(n_obs + coupled) as f64;
        a * a + b * b
    } else {
        0.0
    };
    let d1 = if n_obs > 0 { n_obs + steps * n_x } else { 0 };
    let prior_nnz = match &problem.prior {
        Prior::RandomWalk { .. } => steps * n_theta * (n_theta + 1),
        Prior::Dense { .. } => tri(steps * n_theta),
    };
    let state_nnz = match &problem.state_covariance {
        StateCovariance::Independent { .. } => steps * tri(n_x),
        StateCovariance::Propagated { .. } => steps * (tri(n_x) + n_x * n_x),
        StateCovariance::Dense(_) => tri(steps * n_x),
    };
    let rows_nnz = tri(d1) + tri(n_obs + 1) + 2 * tri(n_obs) + 2 * n_obs * n_x + prior_nnz + state_nnz;
    MARGIN * factor * (BYTES_PER_SOLVE + BYTES_PER_DENSE_ENTRY * dense + BYTES_PER_ROW_OR_NONZERO * rows_nnz as f64)
}

/// Memory a batched stage keeps per batch besides the running solves: the batch's result
/// (θ, S, observed list) and its marginal model's initial covariances.
fn per_batch(problem: &Problem, steps: usize, n_obs: usize) -> f64 {
    let (n_x, n_theta) = (problem.n_x(), problem.n_theta());
    BYTES_PER_BATCH + 8.0 * (steps * n_theta + n_obs * n_obs + 2 * n_obs + n_x * n_x + n_theta * n_theta) as f64
}

fn concurrency(batches: usize, parallel: bool) -> usize {
    if parallel { batches.min(rayon::current_num_threads()).max(1) } else { 1 }
}

/// Estimated memory of the SDP stage: the full horizon (`batch_size = None`) or batches of
/// `batch_size` steps (`parallel`: as many batches at once as rayon has threads), in the
/// default form ([`crate::settings::SdpForm::Reduced`] where it applies).
pub fn estimate_memory_bytes(problem: &Problem, batch_size: Option<usize>, parallel: bool) -> MemoryEstimate {
    estimate_for_form(problem, batch_size, parallel, SdpForm::Reduced)
}

/// [`estimate_memory_bytes`] for the given form.
pub(crate) fn estimate_for_form(problem: &Problem, batch_size: Option<usize>, parallel: bool, form: SdpForm) -> MemoryEstimate {
    let reduced = form == SdpForm::Reduced && super::reduced::applies(problem);
    let n_t = problem.n_t();
    let b = batch_size.unwrap_or(n_t).clamp(1, n_t.max(1));
    let mut worst = 0.0f64;
    let mut k0 = 0;
    let mut batches = 0;
    let mut kept = 0.0f64;
    while k0 < n_t {
        let len = b.min(n_t - k0);
        let mut n_obs = 0;
        for k in k0..k0 + len {
            for i in 0..problem.n_y() {
                n_obs += problem.observed(k, i) as usize;
            }
        }
        worst = worst.max(one_sdp(problem, len, n_obs, reduced));
        kept += per_batch(problem, len, n_obs);
        batches += 1;
        k0 += len;
    }
    let concurrent = if batch_size.is_some() { concurrency(batches, parallel) } else { 1 };
    if batch_size.is_none() {
        kept = 0.0;
    }
    MemoryEstimate {
        bytes: (worst * concurrent as f64 + kept).ceil() as u64,
        per_sdp_bytes: worst.ceil() as u64,
        concurrent,
    }
}

/// The largest batch size whose batched SDP fits in `budget_bytes` (assuming every sample
/// observed, so the answer is safe with missing data); 0 when not even one step fits.
pub fn largest_fitting_batch(problem: &Problem, budget_bytes: u64, parallel: bool) -> usize {
    largest_fitting_batch_for_form(problem, budget_bytes, parallel, SdpForm::Reduced)
}

/// [`largest_fitting_batch`] for the given form.
pub(crate) fn largest_fitting_batch_for_form(problem: &Problem, budget_bytes: u64, parallel: bool, form: SdpForm) -> usize {
    let reduced = form == SdpForm::Reduced && super::reduced::applies(problem);
    let n_t = problem.n_t();
    let n_y = problem.n_y();
    let fits = |b: usize| {
        let batches = n_t.div_ceil(b);
        let conc = concurrency(batches, parallel) as f64;
        let (full, rest) = (n_t / b, n_t % b);
        let mut kept = full as f64 * per_batch(problem, b, b * n_y);
        if rest > 0 {
            kept += per_batch(problem, rest, rest * n_y);
        }
        one_sdp(problem, b, b * n_y, reduced) * conc + kept <= budget_bytes as f64
    };
    // not monotone in b (fewer, larger batches run fewer at once): scan from the largest
    (1..=n_t).rev().find(|&b| fits(b)).unwrap_or(0)
}
