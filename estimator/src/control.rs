//! Progress events, cancellation and deadlines shared by every stage.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};

/// A solver stage, as reported in progress events and timings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// SDP warm start (full horizon or one batch).
    Sdp,
    /// Dual Kalman smoother warm start.
    Smoother,
    /// Quasi-Newton / Newton refinement of the exact cost J.
    Gd,
    /// Laplace approximation of the posterior.
    Posterior,
    /// Automatic choice of the noise scales.
    NoiseScale,
}

/// One progress event: (row, stage, iteration, cost).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProgressEvent {
    /// Output row being solved; `None` when all rows are solved jointly.
    pub row: Option<usize>,
    pub stage: Stage,
    /// Iteration within the stage (for the batched SDP: the number of batches done).
    pub iteration: usize,
    /// The stage's current objective (J for GD; the SDP objective for the SDP stage).
    pub cost: f64,
}

/// A cooperative cancellation flag, cheap to clone and share across threads.
#[derive(Clone, Debug, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    pub fn new() -> Self {
        Self::default()
    }
    /// Request cancellation; every stage checks it at least once per iteration.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// What a running solve consults: where to report progress, whether to stop, and by when.
#[derive(Clone)]
pub struct Control<'a> {
    pub progress: &'a (dyn Fn(&ProgressEvent) + Sync),
    pub cancel: CancelToken,
    pub deadline: Option<Instant>,
    /// The row this control reports for (set by the row loop).
    pub row: Option<usize>,
}

fn no_progress(_: &ProgressEvent) {}

impl<'a> Control<'a> {
    /// No progress reporting, no cancellation, no deadline.
    pub fn none() -> Control<'static> {
        Control { progress: &no_progress, cancel: CancelToken::new(), deadline: None, row: None }
    }
    pub fn new(progress: &'a (dyn Fn(&ProgressEvent) + Sync), cancel: CancelToken, deadline: Option<Instant>) -> Self {
        Control { progress, cancel, deadline, row: None }
    }
    /// The same control, reporting for `row`.
    pub fn for_row(&self, row: usize) -> Control<'a> {
        Control { row: Some(row), ..self.clone() }
    }
    pub fn report(&self, stage: Stage, iteration: usize, cost: f64) {
        (self.progress)(&ProgressEvent { row: self.row, stage, iteration, cost });
    }
    pub fn cancelled(&self) -> bool {
        self.cancel.is_cancelled()
    }
    pub fn past_deadline(&self) -> bool {
        self.deadline.is_some_and(|d| Instant::now() >= d)
    }
    /// Seconds left before the deadline (`None` without one; 0 when past it).
    pub fn remaining_s(&self) -> Option<f64> {
        self.deadline.map(|d| d.saturating_duration_since(Instant::now()).as_secs_f64())
    }
}
