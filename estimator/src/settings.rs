//! Solver settings, with validated construction (`validate()` runs before any work).

use serde::{Deserialize, Serialize};

use crate::error::SettingsError;

/// How the GD stage is started. Decoded through [`WarmStartForm`], which refuses members the
/// kind does not have.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", from = "WarmStartForm")]
pub enum WarmStart {
    /// The SDP surrogate over the whole horizon (thesis variation 1/2).
    SdpFullHorizon,
    /// The SDP on consecutive batches of `batch_size` steps, solved in parallel and concatenated
    /// (thesis variation 3, `mapEstimate_batches`). What a service should run.
    SdpBatched { batch_size: usize },
    /// The prior mean μ_θ (no SDP; `--no-sdp`).
    PriorMean,
    /// The dual Kalman (RTS) smoother for θ with the output covariance held fixed.
    Smoother,
    /// A given θ (time-major, n_T·n_θ), plus bias if estimated.
    Given { theta: Vec<f64> },
    /// Run GD from the SDP (batched with `sdp_batch_size` steps, or over the whole horizon when
    /// `None`), from the smoother and from the prior mean, and keep the lowest final J (the SDP
    /// on ties). The estimate names the winner in `warm_start` and lists every start in
    /// `starts`.
    MultiStart { sdp_batch_size: Option<usize> },
}

/// The accepted JSON of [`WarmStart`]: the same kinds and members, with the unit variants as
/// empty struct variants, because serde's `deny_unknown_fields` holds for a struct variant of an
/// internally tagged enum but not for a unit variant (serde-rs/serde#2123: `{"kind":
/// "smoother", "batch_size": 3}` would decode as `Smoother`).
#[derive(Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", deny_unknown_fields)]
enum WarmStartForm {
    SdpFullHorizon {},
    SdpBatched { batch_size: usize },
    PriorMean {},
    Smoother {},
    Given { theta: Vec<f64> },
    MultiStart { sdp_batch_size: Option<usize> },
}

impl From<WarmStartForm> for WarmStart {
    fn from(f: WarmStartForm) -> Self {
        match f {
            WarmStartForm::SdpFullHorizon {} => WarmStart::SdpFullHorizon,
            WarmStartForm::SdpBatched { batch_size } => WarmStart::SdpBatched { batch_size },
            WarmStartForm::PriorMean {} => WarmStart::PriorMean,
            WarmStartForm::Smoother {} => WarmStart::Smoother,
            WarmStartForm::Given { theta } => WarmStart::Given { theta },
            WarmStartForm::MultiStart { sdp_batch_size } => WarmStart::MultiStart { sdp_batch_size },
        }
    }
}

impl Default for WarmStart {
    fn default() -> Self {
        WarmStart::SdpBatched { batch_size: 10 }
    }
}

/// How output rows are handled.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RowMode {
    /// Each output row its own problem, solved in parallel and stacked (the thesis).
    #[default]
    Separate,
    /// All rows in one problem (Σ_v cross-covariances and the joint prior are kept).
    Joint,
}

/// Settings of the SDP stage (Clarabel).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SdpSettings {
    pub max_iter: u32,
    /// Clarabel's absolute / relative duality-gap and feasibility tolerances.
    pub tol_gap_abs: f64,
    pub tol_gap_rel: f64,
    pub tol_feas: f64,
    /// Refuse an SDP whose estimated solver memory exceeds this many bytes.
    pub memory_budget_bytes: u64,
    /// Solve batches in parallel (rayon).
    pub parallel_batches: bool,
    /// The smallest exact form of the SDP the solver may use (each form falls back to the
    /// next larger one where it is not exact).
    pub form: SdpForm,
    /// Batched reduced form: keep one Clarabel solver for several consecutive batches of the
    /// same structure and update its data instead of setting up a new one per batch
    /// (`estimator::sdp`); `false` sets up every batch afresh (for comparison).
    pub reuse_solver: bool,
}

/// Exact forms of the SDP surrogate (same optimum, different cones; `estimator::sdp`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SdpForm {
    /// S eliminated in closed form: only second-order cones, linear in the horizon (independent
    /// model, one observed output per step, diagonal Σ_v, no matrix scale).
    #[default]
    Reduced,
    /// The first LMI split into an N × N PSD cone and one small second-order cone per
    /// measurement (independent model, one observed output per step).
    Split,
    /// Both LMIs as written (the reference form).
    Whole,
}

impl Default for SdpSettings {
    fn default() -> Self {
        SdpSettings {
            max_iter: 200,
            tol_gap_abs: 1e-8,
            tol_gap_rel: 1e-8,
            tol_feas: 1e-8,
            memory_budget_bytes: 4 << 30,
            parallel_batches: true,
            form: SdpForm::Reduced,
            reuse_solver: true,
        }
    }
}

/// Which descent method the GD stage uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GdMethod {
    /// Newton with a trust region on the block-tridiagonal Hessian where the structure allows
    /// it (independent covariance model, random-walk prior), L-BFGS otherwise.
    #[default]
    Auto,
    /// Limited-memory BFGS with a strong-Wolfe line search.
    Lbfgs,
    /// Newton / trust region on the block-tridiagonal Hessian (independent model only).
    Newton,
}

/// Settings of the GD stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GdSettings {
    pub method: GdMethod,
    /// Stop when ‖∇J‖_∞ ≤ grad_tol · max(1, |J|).
    pub grad_tol: f64,
    /// Stop when the relative decrease of J over an iteration is below this.
    pub cost_rel_tol: f64,
    pub max_iter: usize,
    /// L-BFGS memory.
    pub lbfgs_memory: usize,
    /// Strong-Wolfe constants 0 < c1 < c2 < 1.
    pub wolfe_c1: f64,
    pub wolfe_c2: f64,
}

impl Default for GdSettings {
    fn default() -> Self {
        GdSettings {
            method: GdMethod::Auto,
            grad_tol: 1e-8,
            cost_rel_tol: 1e-12,
            max_iter: 2000,
            lbfgs_memory: 10,
            wolfe_c1: 1e-4,
            wolfe_c2: 0.9,
        }
    }
}

/// How the noise scales are chosen (method note §8). Decoded through [`NoiseScaleForm`]
/// (members the kind does not have are refused).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", from = "NoiseScaleForm")]
pub enum NoiseScaleMode {
    /// Solve exactly the problem as given.
    #[default]
    AsGiven,
    /// Multiply Σ_x and Σ_v by scalars chosen to maximise the Laplace approximation of the
    /// evidence p(y); the chosen factors are reported with the result.
    Evidence,
}

/// The accepted JSON of [`NoiseScaleMode`] (empty struct variants, as [`WarmStartForm`]).
#[derive(Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", deny_unknown_fields)]
enum NoiseScaleForm {
    AsGiven {},
    Evidence {},
}

impl From<NoiseScaleForm> for NoiseScaleMode {
    fn from(f: NoiseScaleForm) -> Self {
        match f {
            NoiseScaleForm::AsGiven {} => NoiseScaleMode::AsGiven,
            NoiseScaleForm::Evidence {} => NoiseScaleMode::Evidence,
        }
    }
}

/// Everything a solve needs besides the problem.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolveSettings {
    pub warm_start: WarmStart,
    pub rows: RowMode,
    pub sdp: SdpSettings,
    pub gd: GdSettings,
    /// Wall-time limit for the whole solve, in seconds.
    pub time_limit_s: Option<f64>,
    /// Compute the Laplace posterior (error bars); costs one Hessian.
    pub posterior: bool,
    pub noise_scale: NoiseScaleMode,
}

impl Default for SolveSettings {
    fn default() -> Self {
        SolveSettings {
            warm_start: WarmStart::default(),
            rows: RowMode::Separate,
            sdp: SdpSettings::default(),
            gd: GdSettings::default(),
            time_limit_s: None,
            posterior: true,
            noise_scale: NoiseScaleMode::AsGiven,
        }
    }
}

impl SolveSettings {
    /// Check every setting; errors name the setting.
    pub fn validate(&self) -> Result<(), SettingsError> {
        if let WarmStart::SdpBatched { batch_size } = self.warm_start {
            if batch_size == 0 {
                return Err(SettingsError::new("warm_start.batch_size", "must be at least 1"));
            }
        }
        if let WarmStart::MultiStart { sdp_batch_size: Some(0) } = self.warm_start {
            return Err(SettingsError::new("warm_start.sdp_batch_size", "must be at least 1"));
        }
        let s = &self.sdp;
        if s.max_iter == 0 {
            return Err(SettingsError::new("sdp.max_iter", "must be at least 1"));
        }
        for (name, v) in [("sdp.tol_gap_abs", s.tol_gap_abs), ("sdp.tol_gap_rel", s.tol_gap_rel), ("sdp.tol_feas", s.tol_feas)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(SettingsError::new(name, "must be a positive finite number"));
            }
        }
        if s.memory_budget_bytes == 0 {
            return Err(SettingsError::new("sdp.memory_budget_bytes", "must be positive"));
        }
        let g = &self.gd;
        if !(g.grad_tol.is_finite() && g.grad_tol >= 0.0) {
            return Err(SettingsError::new("gd.grad_tol", "must be a finite number >= 0"));
        }
        if !(g.cost_rel_tol.is_finite() && g.cost_rel_tol >= 0.0) {
            return Err(SettingsError::new("gd.cost_rel_tol", "must be a finite number >= 0"));
        }
        if g.lbfgs_memory == 0 {
            return Err(SettingsError::new("gd.lbfgs_memory", "must be at least 1"));
        }
        if !(0.0 < g.wolfe_c1 && g.wolfe_c1 < g.wolfe_c2 && g.wolfe_c2 < 1.0) {
            return Err(SettingsError::new("gd.wolfe_c1", "need 0 < wolfe_c1 < wolfe_c2 < 1"));
        }
        if let Some(t) = self.time_limit_s {
            if !(t.is_finite() && t > 0.0) {
                return Err(SettingsError::new("time_limit_s", "must be a positive finite number of seconds"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    /// Every warm-start and noise-scale kind refuses a member it does not have, the unit kinds
    /// too (serde alone lets those through), and the error names the member; what serialises
    /// decodes back.
    #[test]
    fn tagged_settings_refuse_members_their_kind_does_not_have() {
        let starts = [
            WarmStart::SdpFullHorizon,
            WarmStart::SdpBatched { batch_size: 4 },
            WarmStart::PriorMean,
            WarmStart::Smoother,
            WarmStart::Given { theta: vec![0.5] },
            WarmStart::MultiStart { sdp_batch_size: None },
            WarmStart::MultiStart { sdp_batch_size: Some(3) },
        ];
        for w in starts {
            let mut v = serde_json::to_value(&w).unwrap();
            assert_eq!(serde_json::from_value::<WarmStart>(v.clone()).unwrap(), w);
            v["batch_sise"] = json!(3);
            let e = serde_json::from_value::<WarmStart>(v.clone()).expect_err(&v.to_string()).to_string();
            assert!(e.contains("unknown field `batch_sise`"), "{v}: {e}");
        }
        let e = serde_json::from_value::<WarmStart>(json!({"kind": "smoother", "batch_size": 3})).unwrap_err().to_string();
        assert!(e.contains("unknown field `batch_size`"), "{e}");
        // multi_start's member is optional.
        let m: WarmStart = serde_json::from_value(json!({"kind": "multi_start"})).unwrap();
        assert_eq!(m, WarmStart::MultiStart { sdp_batch_size: None });
        for n in [NoiseScaleMode::AsGiven, NoiseScaleMode::Evidence] {
            let mut v = serde_json::to_value(&n).unwrap();
            assert_eq!(serde_json::from_value::<NoiseScaleMode>(v.clone()).unwrap(), n);
            v["factor"] = json!(2);
            let e = serde_json::from_value::<NoiseScaleMode>(v.clone()).expect_err(&v.to_string()).to_string();
            assert!(e.contains("unknown field `factor`"), "{v}: {e}");
        }
        let s: SolveSettings = serde_json::from_value(json!({"warm_start": {"kind": "smoother"}, "noise_scale": {"kind": "evidence"}})).unwrap();
        assert_eq!((s.warm_start, s.noise_scale), (WarmStart::Smoother, NoiseScaleMode::Evidence));
    }
}
