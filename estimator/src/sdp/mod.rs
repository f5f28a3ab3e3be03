//! SDP stage with Clarabel's PSD cones, full horizon and batched. OWNER: SDP helper.

use crate::control::Control;
use crate::error::EstimatorError;
use crate::problem::Problem;
use crate::result::SdpReport;
use crate::settings::SdpSettings;

/// The SDP warm start.
#[derive(Clone, Debug, PartialEq)]
pub struct SdpOutcome {
    /// z = [θ; b] from the SDP (θ's of the batches concatenated).
    pub z: Vec<f64>,
    pub report: SdpReport,
}

/// Solve the SDP surrogate over the whole horizon (`batch_size = None`) or per batch of
/// `batch_size` steps (batches in parallel when `settings.parallel_batches`). Refuses with
/// `EstimatorError::SdpTooLarge` when the estimated memory exceeds the budget.
pub fn warm_start(problem: &Problem, batch_size: Option<usize>, settings: &SdpSettings, ctl: &Control) -> Result<SdpOutcome, EstimatorError> {
    let _ = (problem, batch_size, settings, ctl);
    todo!("SDP helper")
}
