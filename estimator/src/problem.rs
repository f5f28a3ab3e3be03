//! The estimation problem: model, noise models, prior, and their validation.
//!
//! Symbols follow the method note (`docs/method.md`); the table in `docs/glossary.md` maps each
//! field to its paper symbol and to the MATLAB reference's input name.
//!
//! Layout conventions used everywhere in this crate:
//! - time-indexed data are matrices with one row per step: `nominal_state` is n_T × n_x,
//!   `measurements` is n_T × n_y;
//! - θ is stacked **time-major**, each C_k **row-major**: `theta[k*n_θ + i*n_x + j] = C_k[i, j]`,
//!   n_θ = n_y·n_x (the reference's `nominalVecC` layout);
//! - the GD decision vector is z = [θ; b] with the bias b (n_y entries) present only when
//!   `estimate_bias` is set.

use faer::Mat;

use crate::error::ProblemError;

/// A quantity given either once for every step, or once per step.
#[derive(Clone, Debug, PartialEq)]
pub enum PerStep<T> {
    /// The same value at every step.
    Constant(T),
    /// One value per step (length checked by validation).
    Varying(Vec<T>),
}

impl<T> PerStep<T> {
    /// The value at step `k` (the constant for every `k`).
    pub fn at(&self, k: usize) -> &T {
        match self {
            PerStep::Constant(v) => v,
            PerStep::Varying(v) => &v[k],
        }
    }
    /// Number of stored values (1 for `Constant`).
    pub fn stored(&self) -> usize {
        match self {
            PerStep::Constant(_) => 1,
            PerStep::Varying(v) => v.len(),
        }
    }
    /// Iterate `(k, value)` over the stored values (k = 0 for a constant).
    pub fn iter_stored(&self) -> impl Iterator<Item = (usize, &T)> {
        let s: &[T] = match self {
            PerStep::Constant(v) => std::slice::from_ref(v),
            PerStep::Varying(v) => v,
        };
        s.iter().enumerate()
    }
    /// Apply `f` to every stored value.
    pub fn map<U>(&self, mut f: impl FnMut(&T) -> U) -> PerStep<U> {
        match self {
            PerStep::Constant(v) => PerStep::Constant(f(v)),
            PerStep::Varying(v) => PerStep::Varying(v.iter().map(f).collect()),
        }
    }
    /// Restrict to steps `start..start+len` (a constant stays constant).
    pub fn slice(&self, start: usize, len: usize) -> PerStep<T>
    where
        T: Clone,
    {
        match self {
            PerStep::Constant(v) => PerStep::Constant(v.clone()),
            PerStep::Varying(v) => PerStep::Varying(v[start..start + len].to_vec()),
        }
    }
}

/// The measurement-noise covariance Σ_v (`sigmaV`).
#[derive(Clone, Debug, PartialEq)]
pub enum MeasurementNoise {
    /// Block-diagonal Σ_v = blockdiag(Σ_v,0, …): noise independent between steps (the usual case).
    Blocks(PerStep<Mat<f64>>),
    /// An explicit dense (n_T·n_y)² covariance (reference-form problems whose `sigmaV` is not
    /// block-diagonal); only the dense evaluator handles it.
    Dense(Mat<f64>),
}

impl MeasurementNoise {
    /// Σ_v,k (n_y × n_y): the k-th diagonal block.
    pub fn block(&self, k: usize, n_y: usize) -> Mat<f64> {
        match self {
            MeasurementNoise::Blocks(b) => b.at(k).clone(),
            MeasurementNoise::Dense(m) => Mat::from_fn(n_y, n_y, |i, j| m[(k * n_y + i, k * n_y + j)]),
        }
    }
}

/// The covariance Σ_x of the state deviations δx_k = x_k − x̄_k over the horizon
/// (`sigmaX` in the reference).
#[derive(Clone, Debug, PartialEq)]
pub enum StateCovariance {
    /// **Independent** model (the thesis' seabed code): Σ_x = blockdiag(Σ_x,0, …, Σ_x,n_T−1),
    /// state deviations at different steps uncorrelated. Each block is n_x × n_x.
    Independent {
        /// Σ_x,k, the per-step blocks.
        blocks: PerStep<Mat<f64>>,
    },
    /// **Propagated** model (the paper): Σ_x = 𝒜 Σ_wx 𝒜ᵀ, i.e. δx_0 ~ N(0, Σ_x0) and
    /// δx_{k+1} = A_k δx_k + w_k with w_k ~ N(0, Σ_w,k).
    Propagated {
        /// A_k, k = 0 .. n_T−2 (a `Varying` list has n_T − 1 entries).
        transition: PerStep<Mat<f64>>,
        /// Σ_x0, covariance of the initial state.
        initial: Mat<f64>,
        /// Σ_w,k, k = 0 .. n_T−2 (a `Varying` list has n_T − 1 entries).
        process_noise: PerStep<Mat<f64>>,
    },
    /// An explicit dense (n_T·n_x)² covariance, for reference-form problems whose `sigmaX` has
    /// no recognised structure. Only the dense O(n_T³) evaluator handles it.
    Dense(Mat<f64>),
}

/// The prior on θ (`sigmaC` and `nominalVecC` in the reference).
#[derive(Clone, Debug, PartialEq)]
pub enum Prior {
    /// Random walk θ_0 ~ N(μ_θ,0, Σ_θ0), θ_{k+1} − μ_θ,k+1 = θ_k − μ_θ,k + η_k, η_k ~ N(0, Σ_η,k).
    ///
    /// The classic form with a constant drift μ_η has `mean[k] = μ_θ0 + k·μ_η`
    /// (see [`Prior::random_walk`]). The prior term of J is
    /// (θ_0−μ_0)ᵀΣ_θ0⁻¹(θ_0−μ_0) + Σ_k d_kᵀ Σ_η,k⁻¹ d_k with d_k = (θ_{k+1}−μ_{k+1}) − (θ_k−μ_k).
    RandomWalk {
        /// μ_θ,k stacked as an n_T × n_θ matrix (row k = prior mean of θ_k).
        mean: Mat<f64>,
        /// Σ_θ0 (n_θ × n_θ).
        initial_cov: Mat<f64>,
        /// Σ_η,k, k = 0 .. n_T−2 (a `Varying` list has n_T − 1 entries).
        step_cov: PerStep<Mat<f64>>,
    },
    /// Explicit prior mean (n_T·n_θ) and dense covariance Σ_θ ((n_T·n_θ)²).
    Dense {
        /// μ_θ, time-major.
        mean: Vec<f64>,
        /// Σ_θ.
        cov: Mat<f64>,
    },
}

impl Prior {
    /// The random-walk prior with constant drift: mean_k = μ_θ0 + k·μ_η, Σ_η constant.
    pub fn random_walk(
        n_t: usize,
        initial_mean: &[f64],
        drift: &[f64],
        initial_cov: Mat<f64>,
        step_cov: Mat<f64>,
    ) -> Prior {
        let n_theta = initial_mean.len();
        let mean = Mat::from_fn(n_t, n_theta, |k, i| {
            initial_mean[i] + k as f64 * drift.get(i).copied().unwrap_or(0.0)
        });
        Prior::RandomWalk { mean, initial_cov, step_cov: PerStep::Constant(step_cov) }
    }

    /// The prior mean μ_θ, time-major (length n_T·n_θ).
    pub fn mean_vector(&self) -> Vec<f64> {
        match self {
            Prior::RandomWalk { mean, .. } => {
                let (n_t, n_theta) = (mean.nrows(), mean.ncols());
                let mut v = Vec::with_capacity(n_t * n_theta);
                for k in 0..n_t {
                    for i in 0..n_theta {
                        v.push(mean[(k, i)]);
                    }
                }
                v
            }
            Prior::Dense { mean, .. } => mean.clone(),
        }
    }
}

/// Scaling of the SDP stage (reference: `desiredSnr`, `matrixScale`).
#[derive(Clone, Debug, PartialEq)]
pub struct SdpScaling {
    /// desiredSnr; the first LMI is scaled by 10^p with p = (desiredSnr − 15)/5. A congruence:
    /// it changes conditioning only, not the optimum.
    pub desired_snr: f64,
    /// M in tr(M S Mᵀ − I), (n_T·n_y)², identity when `None`.
    pub matrix_scale: Option<Mat<f64>>,
}

impl Default for SdpScaling {
    fn default() -> Self {
        SdpScaling { desired_snr: 15.0, matrix_scale: None }
    }
}

impl SdpScaling {
    /// p = (desiredSnr − 15)/5.
    pub fn exponent(&self) -> f64 {
        (self.desired_snr - 15.0) / 5.0
    }
}

/// A linear time-varying system x_{k+1} = A_k x_k + B_k u_k (used to build the nominal state
/// and, with process noise, the propagated covariance model).
#[derive(Clone, Debug, PartialEq)]
pub struct LinearSystem {
    /// A_k (n_x × n_x).
    pub A: PerStep<Mat<f64>>,
    /// B_k (n_x × n_u).
    pub B: PerStep<Mat<f64>>,
    /// Sample time in seconds (informational; A and B are already discrete).
    pub dt: f64,
}

impl LinearSystem {
    /// The nominal state trajectory x̄ (`nominalX`): x̄_0 = μ_x0, x̄_{k+1} = A_k x̄_k + B_k u_k.
    /// `inputs` is n_T × n_u (row k = u_k; the last row is unused). Returns n_T × n_x.
    pub fn nominal_state(&self, initial_mean: &[f64], inputs: &Mat<f64>) -> Result<Mat<f64>, ProblemError> {
        let n_t = inputs.nrows();
        let n_x = initial_mean.len();
        let a0 = self.A.at(0);
        let b0 = self.B.at(0);
        if a0.nrows() != n_x || a0.ncols() != n_x {
            return Err(ProblemError::shape("system.A", Some(0), (n_x, n_x), (a0.nrows(), a0.ncols())));
        }
        if b0.nrows() != n_x || b0.ncols() != inputs.ncols() {
            return Err(ProblemError::shape(
                "system.B",
                Some(0),
                (n_x, inputs.ncols()),
                (b0.nrows(), b0.ncols()),
            ));
        }
        for (field, ps) in [("system.A", &self.A), ("system.B", &self.B)] {
            if let PerStep::Varying(v) = ps {
                if v.len() + 1 < n_t {
                    return Err(ProblemError::Length {
                        field: field.into(),
                        expected: n_t.saturating_sub(1),
                        found: v.len(),
                    });
                }
            }
        }
        let mut x = Mat::zeros(n_t, n_x);
        for j in 0..n_x {
            x[(0, j)] = initial_mean[j];
        }
        for k in 0..n_t.saturating_sub(1) {
            let (a, b) = (self.A.at(k), self.B.at(k));
            if a.nrows() != n_x || a.ncols() != n_x {
                return Err(ProblemError::shape("system.A", Some(k), (n_x, n_x), (a.nrows(), a.ncols())));
            }
            if b.nrows() != n_x || b.ncols() != inputs.ncols() {
                return Err(ProblemError::shape(
                    "system.B",
                    Some(k),
                    (n_x, inputs.ncols()),
                    (b.nrows(), b.ncols()),
                ));
            }
            for i in 0..n_x {
                let mut s = 0.0;
                for j in 0..n_x {
                    s += a[(i, j)] * x[(k, j)];
                }
                for j in 0..inputs.ncols() {
                    s += b[(i, j)] * inputs[(k, j)];
                }
                x[(k + 1, i)] = s;
            }
        }
        Ok(x)
    }
}

/// One MAP estimation problem (validated: construct it with [`Problem::new`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Problem {
    /// x̄_k (`nominalX`), n_T × n_x.
    pub nominal_state: Mat<f64>,
    /// y_k (`measuredY`), n_T × n_y; NaN marks a missing sample (skipped by the likelihood).
    pub measurements: Mat<f64>,
    /// Σ_v (`sigmaV`).
    pub measurement_noise: MeasurementNoise,
    /// Σ_x (`sigmaX`).
    pub state_covariance: StateCovariance,
    /// Prior on θ (`nominalVecC`, `sigmaC`).
    pub prior: Prior,
    /// Estimate a constant output bias b (`estimateBias`).
    pub estimate_bias: bool,
    /// SDP scaling (`desiredSnr`, `matrixScale`).
    pub sdp_scaling: SdpScaling,
}

impl Problem {
    /// Build and validate a problem. All the checks of [`Problem::validate`] run here.
    pub fn new(
        nominal_state: Mat<f64>,
        measurements: Mat<f64>,
        measurement_noise: MeasurementNoise,
        state_covariance: StateCovariance,
        prior: Prior,
        estimate_bias: bool,
        sdp_scaling: SdpScaling,
    ) -> Result<Problem, ProblemError> {
        let p = Problem {
            nominal_state,
            measurements,
            measurement_noise,
            state_covariance,
            prior,
            estimate_bias,
            sdp_scaling,
        };
        p.validate()?;
        Ok(p)
    }

    /// Horizon n_T.
    pub fn n_t(&self) -> usize {
        self.measurements.nrows()
    }
    /// State dimension n_x.
    pub fn n_x(&self) -> usize {
        self.nominal_state.ncols()
    }
    /// Number of outputs n_y.
    pub fn n_y(&self) -> usize {
        self.measurements.ncols()
    }
    /// n_θ = n_y·n_x, parameters per step.
    pub fn n_theta(&self) -> usize {
        self.n_y() * self.n_x()
    }
    /// Length of the GD decision vector z = [θ; b].
    pub fn n_decision(&self) -> usize {
        self.n_t() * self.n_theta() + if self.estimate_bias { self.n_y() } else { 0 }
    }
    /// Whether y_k[i] is observed (finite).
    pub fn observed(&self, k: usize, i: usize) -> bool {
        self.measurements[(k, i)].is_finite()
    }
    /// Number of observed scalar measurements.
    pub fn n_observed(&self) -> usize {
        let mut n = 0;
        for k in 0..self.n_t() {
            for i in 0..self.n_y() {
                n += self.observed(k, i) as usize;
            }
        }
        n
    }

    /// Check shapes, finiteness, symmetry and positive definiteness of every covariance.
    /// Errors name the field, the step and (for definiteness) the offending eigenvalue.
    pub fn validate(&self) -> Result<(), ProblemError> {
        crate::validate::validate(self)
    }

    /// The single-output problem of output row `i` (the thesis solves each row separately and
    /// stacks the results): y_k[i], Σ_v,k[i,i], the prior restricted to row i of every C_k, the
    /// matrix scale restricted to that row's measurements, and b_i.
    pub fn row(&self, i: usize) -> Problem {
        let (n_t, n_x, n_y) = (self.n_t(), self.n_x(), self.n_y());
        assert!(i < n_y, "row {i} out of range (n_y = {n_y})");
        let n_theta = n_y * n_x;
        let measurements = Mat::from_fn(n_t, 1, |k, _| self.measurements[(k, i)]);
        let measurement_noise = match &self.measurement_noise {
            MeasurementNoise::Blocks(b) => MeasurementNoise::Blocks(b.map(|m| Mat::from_fn(1, 1, |_, _| m[(i, i)]))),
            MeasurementNoise::Dense(m) => {
                MeasurementNoise::Dense(Mat::from_fn(n_t, n_t, |a, b| m[(a * n_y + i, b * n_y + i)]))
            }
        };
        let sub = |m: &Mat<f64>| Mat::from_fn(n_x, n_x, |a, b| m[(i * n_x + a, i * n_x + b)]);
        let prior = match &self.prior {
            Prior::RandomWalk { mean, initial_cov, step_cov } => Prior::RandomWalk {
                mean: Mat::from_fn(n_t, n_x, |k, j| mean[(k, i * n_x + j)]),
                initial_cov: sub(initial_cov),
                step_cov: step_cov.map(sub),
            },
            Prior::Dense { mean, cov } => {
                let idx: Vec<usize> =
                    (0..n_t).flat_map(|k| (0..n_x).map(move |j| k * n_theta + i * n_x + j)).collect();
                Prior::Dense {
                    mean: idx.iter().map(|&a| mean[a]).collect(),
                    cov: Mat::from_fn(idx.len(), idx.len(), |a, b| cov[(idx[a], idx[b])]),
                }
            }
        };
        let matrix_scale = self
            .sdp_scaling
            .matrix_scale
            .as_ref()
            .map(|m| Mat::from_fn(n_t, n_t, |a, b| m[(a * n_y + i, b * n_y + i)]));
        Problem {
            nominal_state: self.nominal_state.clone(),
            measurements,
            measurement_noise,
            state_covariance: self.state_covariance.clone(),
            prior,
            estimate_bias: self.estimate_bias,
            sdp_scaling: SdpScaling { desired_snr: self.sdp_scaling.desired_snr, matrix_scale },
        }
    }
}

/// Index of C_k[i, j] in θ.
#[inline]
pub fn theta_index(n_y: usize, n_x: usize, k: usize, i: usize, j: usize) -> usize {
    k * n_y * n_x + i * n_x + j
}
