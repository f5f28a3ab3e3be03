//! The "sonar-based SLAM" baseline the thesis compared SDP-GD against (method note §7): after
//! Roman & Singh (2007), reduced to one submap.
//!
//! 1. **Dead reckoning** ([`dead_reckoning`]): p_{k+1} = p_k + R(φ_k, θ_k, ψ_k) v_b,k Δt_k,
//!    Δt_k = t_{k+1} − t_k.
//! 2. **Kalman filter** ([`kalman_track`]) on s = [x y z vx vy vz] with a constant-velocity
//!    process driven by white acceleration noise, measuring the world-frame DVL velocity
//!    R_k v_b,k and, when given, the depth z_k.
//! 3. **Map** ([`SonarMap`]): the filtered positions of an earlier run (the map run) and its
//!    ranges, optionally low-passed by the zero-phase 4th-order Butterworth filter
//!    ([`super::filter`]), in a k-d tree on horizontal position (x, y).
//! 4. **Lookup** ([`sonar_slam`]): each filtered position of the test run → its k nearest map
//!    points → the reconstructed range (the nearest point's range for k = 1, inverse-distance
//!    weighting for k > 1).
//!
//! # Frames and conventions
//!
//! - World frame **NED**: x north, y east, z down (so z is depth, positive below the surface).
//! - Body frame **FRD**: x forward, y right (starboard), z down. DVL velocities are given in it.
//! - Attitude (roll φ, pitch θ, yaw ψ) in radians, **ZYX Euler**: the body-to-world rotation is
//!   R = R_z(ψ) R_y(θ) R_x(φ) ([`body_to_world`]). Positive pitch is nose up (a forward velocity
//!   then has a negative, i.e. upward, z component); positive yaw turns from north to east.
//! - A velocity sample with any NaN component, or with a NaN attitude, is a dropout: the Kalman
//!   filter skips that velocity update, and dead reckoning holds the last valid world-frame
//!   velocity (zero before the first one).
//!
//! Everything is deterministic.

use std::collections::HashMap;

use faer::linalg::solvers::Solve;
use faer::{Mat, Side};
use kiddo::{KdTree, SquaredEuclidean};
use serde::{Deserialize, Serialize};

use super::BaselineError;
use super::filter::LowPassFilter;

/// Navigation and sonar data of one run (n samples).
#[derive(Clone, Debug, PartialEq)]
pub struct Navigation {
    /// Sample times t_k in seconds, finite and strictly increasing.
    pub time: Vec<f64>,
    /// DVL velocity v_b,k in the body frame FRD (forward, right, down), m/s, n × 3. A row with a
    /// NaN is a dropout.
    pub body_velocity: Mat<f64>,
    /// Attitude per sample: columns roll φ, pitch θ, yaw ψ in radians (ZYX Euler), n × 3. NaN
    /// makes that sample's velocity unusable.
    pub attitude: Mat<f64>,
    /// Measured depth z_k in metres (NED z, positive down), n entries, NaN where missing; `None`
    /// when no depth sensor.
    pub depth: Option<Vec<f64>>,
    /// Sonar (or DVL-beam) range to the seabed r_k in metres, n entries, NaN where missing.
    pub ranges: Vec<f64>,
    /// Initial position p_0 (NED, metres).
    pub initial_position: [f64; 3],
}

impl Navigation {
    /// Number of samples n.
    pub fn len(&self) -> usize {
        self.time.len()
    }

    /// Whether the run has no samples.
    pub fn is_empty(&self) -> bool {
        self.time.is_empty()
    }

    /// Check lengths, shapes, time ordering and finiteness (NaN is allowed where documented;
    /// infinities never). Field names are prefixed with `name` (e.g. `map_run.time`).
    pub fn validate(&self, name: &str) -> Result<(), BaselineError> {
        let n = self.time.len();
        let f = |field: &str| format!("{name}.{field}");
        if n == 0 {
            return Err(BaselineError::input(&f("time"), None, "needs at least one sample"));
        }
        for (k, &t) in self.time.iter().enumerate() {
            if !t.is_finite() {
                return Err(BaselineError::input(&f("time"), Some(k), format!("must be finite, found {t}")));
            }
            if k > 0 && t <= self.time[k - 1] {
                return Err(BaselineError::input(
                    &f("time"),
                    Some(k),
                    format!("must be strictly increasing, found {t} after {}", self.time[k - 1]),
                ));
            }
        }
        for (field, m) in [("body_velocity", &self.body_velocity), ("attitude", &self.attitude)] {
            if m.nrows() != n || m.ncols() != 3 {
                return Err(BaselineError::input(
                    &f(field),
                    None,
                    format!("must be {n}x3 (one row per sample), found {}x{}", m.nrows(), m.ncols()),
                ));
            }
            for k in 0..n {
                for j in 0..3 {
                    if m[(k, j)].is_infinite() {
                        return Err(BaselineError::input(&f(field), Some(k), "infinite value (use NaN for missing)"));
                    }
                }
            }
        }
        let lists: [(&str, Option<&Vec<f64>>); 2] = [("depth", self.depth.as_ref()), ("ranges", Some(&self.ranges))];
        for (field, list) in lists {
            if let Some(v) = list {
                if v.len() != n {
                    return Err(BaselineError::input(
                        &f(field),
                        None,
                        format!("must have {n} entries (one per sample), found {}", v.len()),
                    ));
                }
                if let Some(k) = v.iter().position(|x| x.is_infinite()) {
                    return Err(BaselineError::input(&f(field), Some(k), "infinite value (use NaN for missing)"));
                }
            }
        }
        if self.initial_position.iter().any(|v| !v.is_finite()) {
            return Err(BaselineError::input(&f("initial_position"), None, "must be finite"));
        }
        Ok(())
    }

    /// World-frame velocity R_k v_b,k at sample k, `None` for a dropout.
    pub fn world_velocity(&self, k: usize) -> Option<[f64; 3]> {
        let v = [self.body_velocity[(k, 0)], self.body_velocity[(k, 1)], self.body_velocity[(k, 2)]];
        let a = [self.attitude[(k, 0)], self.attitude[(k, 1)], self.attitude[(k, 2)]];
        if v.iter().chain(&a).any(|x| !x.is_finite()) {
            return None;
        }
        let r = body_to_world(a[0], a[1], a[2]);
        Some(std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2]))
    }
}

/// The body-to-world rotation R = R_z(ψ) R_y(θ) R_x(φ) (ZYX Euler; FRD body, NED world), row-major.
pub fn body_to_world(roll: f64, pitch: f64, yaw: f64) -> [[f64; 3]; 3] {
    let (sf, cf) = roll.sin_cos();
    let (st, ct) = pitch.sin_cos();
    let (sp, cp) = yaw.sin_cos();
    [
        [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
        [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
        [-st, ct * sf, ct * cf],
    ]
}

/// Dead-reckoned positions (n × 3, NED): p_0 = `initial_position`,
/// p_{k+1} = p_k + R_k v_b,k (t_{k+1} − t_k); a dropout holds the last valid world velocity.
pub fn dead_reckoning(nav: &Navigation) -> Result<Mat<f64>, BaselineError> {
    nav.validate("navigation")?;
    let n = nav.len();
    let mut p = Mat::zeros(n, 3);
    let mut pos = nav.initial_position;
    let mut vel = [0.0; 3];
    for k in 0..n {
        for j in 0..3 {
            p[(k, j)] = pos[j];
        }
        if k + 1 < n {
            if let Some(v) = nav.world_velocity(k) {
                vel = v;
            }
            let dt = nav.time[k + 1] - nav.time[k];
            for j in 0..3 {
                pos[j] += vel[j] * dt;
            }
        }
    }
    Ok(p)
}

/// Noise settings of the position/velocity Kalman filter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KalmanSettings {
    /// σ_a: square root of the spectral density of the white acceleration driving the
    /// constant-velocity model, m/s^{3/2} (per axis). Q over Δt is
    /// σ_a² [[Δt³/3 I, Δt²/2 I], [Δt²/2 I, Δt I]]. Default 0.05.
    pub acceleration_noise: f64,
    /// Standard deviation of each world-frame DVL velocity component, m/s. Default 0.02.
    pub dvl_noise_std: f64,
    /// Standard deviation of the depth measurement, m. Default 0.05.
    pub depth_noise_std: f64,
    /// Standard deviation of the initial position per axis, m (0: known exactly). Default 0.
    pub initial_position_std: f64,
    /// Standard deviation of the initial velocity per axis (prior mean 0), m/s. Default 1.
    pub initial_velocity_std: f64,
}

impl Default for KalmanSettings {
    fn default() -> Self {
        KalmanSettings {
            acceleration_noise: 0.05,
            dvl_noise_std: 0.02,
            depth_noise_std: 0.05,
            initial_position_std: 0.0,
            initial_velocity_std: 1.0,
        }
    }
}

impl KalmanSettings {
    /// Check every noise level; errors name the setting (prefixed by `prefix`).
    pub fn validate(&self, prefix: &str) -> Result<(), BaselineError> {
        let name = |f: &str| if prefix.is_empty() { f.to_string() } else { format!("{prefix}.{f}") };
        for (field, v) in [
            ("acceleration_noise", self.acceleration_noise),
            ("initial_position_std", self.initial_position_std),
            ("initial_velocity_std", self.initial_velocity_std),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(BaselineError::setting(&name(field), format!("must be a finite number >= 0, found {v}")));
            }
        }
        for (field, v) in [("dvl_noise_std", self.dvl_noise_std), ("depth_noise_std", self.depth_noise_std)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(BaselineError::setting(
                    &name(field),
                    format!("must be a positive finite number, found {v}"),
                ));
            }
        }
        Ok(())
    }
}

/// The Kalman filter's output for one run.
#[derive(Clone, Debug, PartialEq)]
pub struct KalmanTrack {
    /// Filtered positions E[p_k | data up to k], n × 3 (NED).
    pub positions: Mat<f64>,
    /// Filtered velocities, n × 3 (NED).
    pub velocities: Mat<f64>,
    /// Standard deviations of the position components (square roots of the covariance
    /// diagonal), n × 3.
    pub position_std: Mat<f64>,
}

/// The linear Kalman filter on s = [x y z vx vy vz]: prior s_0 ~ N([p_0; 0],
/// diag(σ_p0² I, σ_v0² I)); between samples the constant-velocity prediction
/// s_k = F s_{k−1} + w, F = [[I, Δt I], [0, I]], w ~ N(0, Q) (see [`KalmanSettings`]); at each
/// sample the update with the world-frame DVL velocity (noise σ_dvl² I) and the depth
/// (noise σ_d²) when present. Positions are the filtered (not smoothed) estimates.
pub fn kalman_track(nav: &Navigation, settings: &KalmanSettings) -> Result<KalmanTrack, BaselineError> {
    nav.validate("navigation")?;
    settings.validate("kalman")?;
    let n = nav.len();
    let mut s = Mat::<f64>::zeros(6, 1);
    let mut p = Mat::<f64>::zeros(6, 6);
    for j in 0..3 {
        s[(j, 0)] = nav.initial_position[j];
        p[(j, j)] = settings.initial_position_std.powi(2);
        p[(3 + j, 3 + j)] = settings.initial_velocity_std.powi(2);
    }
    let q = settings.acceleration_noise.powi(2);
    let mut track =
        KalmanTrack { positions: Mat::zeros(n, 3), velocities: Mat::zeros(n, 3), position_std: Mat::zeros(n, 3) };
    for k in 0..n {
        if k > 0 {
            let dt = nav.time[k] - nav.time[k - 1];
            let f = Mat::from_fn(6, 6, |i, j| {
                if i == j {
                    1.0
                } else if j == i + 3 {
                    dt
                } else {
                    0.0
                }
            });
            let qm = Mat::from_fn(6, 6, |i, j| {
                if i % 3 != j % 3 {
                    0.0
                } else {
                    match (i < 3, j < 3) {
                        (true, true) => q * dt.powi(3) / 3.0,
                        (false, false) => q * dt,
                        _ => q * dt * dt / 2.0,
                    }
                }
            });
            s = &f * &s;
            p = &f * &p * f.transpose() + &qm;
        }
        // Measurements at sample k: rows of H select state components.
        let mut rows: Vec<(usize, f64, f64)> = Vec::with_capacity(4); // (state index, value, variance)
        if let Some(v) = nav.world_velocity(k) {
            for (j, vj) in v.into_iter().enumerate() {
                rows.push((3 + j, vj, settings.dvl_noise_std.powi(2)));
            }
        }
        if let Some(d) = nav.depth.as_ref().map(|d| d[k]).filter(|d| d.is_finite()) {
            rows.push((2, d, settings.depth_noise_std.powi(2)));
        }
        if !rows.is_empty() {
            let m = rows.len();
            // S = H P Hᵀ + R, P Hᵀ = columns of P.
            let pht = Mat::from_fn(6, m, |i, r| p[(i, rows[r].0)]);
            let sm = Mat::from_fn(m, m, |r, c| p[(rows[r].0, rows[c].0)] + if r == c { rows[r].2 } else { 0.0 });
            let llt = sm.llt(Side::Lower).map_err(|_| BaselineError::Numerical {
                field: "kalman".into(),
                reason: format!("innovation covariance at sample {k} is not positive definite"),
            })?;
            let innov = Mat::from_fn(m, 1, |r, _| rows[r].1 - s[(rows[r].0, 0)]);
            let kt = llt.solve(pht.transpose()); // Kᵀ = S⁻¹ H P
            s = &s + kt.transpose() * &innov;
            // Joseph-free symmetric form P − K S Kᵀ = P − P Hᵀ Kᵀ, symmetrised.
            let upd = &p - &pht * &kt;
            p = Mat::from_fn(6, 6, |i, j| 0.5 * (upd[(i, j)] + upd[(j, i)]));
        }
        for j in 0..3 {
            track.positions[(k, j)] = s[(j, 0)];
            track.velocities[(k, j)] = s[(3 + j, 0)];
            track.position_std[(k, j)] = p[(j, j)].max(0.0).sqrt();
        }
    }
    Ok(track)
}

/// Settings of the sonar-SLAM baseline (serde: every field optional, defaults as documented).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SonarSlamSettings {
    /// k, the number of nearest map points per lookup (≥ 1). Default 1 (the nearest point's
    /// range); for k > 1 the ranges are averaged with inverse-distance weights 1/d.
    pub neighbours: usize,
    /// Low-pass the map run's ranges (4th-order Butterworth, zero phase) before building the map.
    /// Default false.
    pub prefilter: bool,
    /// Cutoff of the pre-filter in Hz (0 < cutoff < sample rate / 2). Default 0.1.
    pub prefilter_cutoff_hz: f64,
    /// Sample rate of the pre-filter in Hz; `None` (default): 1 / median sample interval of the
    /// map run.
    pub prefilter_sample_rate_hz: Option<f64>,
    /// The Kalman filter's noise levels.
    pub kalman: KalmanSettings,
}

impl Default for SonarSlamSettings {
    fn default() -> Self {
        SonarSlamSettings {
            neighbours: 1,
            prefilter: false,
            prefilter_cutoff_hz: 0.1,
            prefilter_sample_rate_hz: None,
            kalman: KalmanSettings::default(),
        }
    }
}

impl SonarSlamSettings {
    /// Check every setting that does not depend on the data (the cutoff against a derived
    /// sample rate is checked when the map is built); errors name the setting.
    pub fn validate(&self) -> Result<(), BaselineError> {
        if self.neighbours == 0 {
            return Err(BaselineError::setting("neighbours", "must be at least 1"));
        }
        if self.prefilter {
            match self.prefilter_sample_rate_hz {
                Some(fs) => {
                    LowPassFilter::with_field_names(
                        fs,
                        self.prefilter_cutoff_hz,
                        "prefilter_sample_rate_hz",
                        "prefilter_cutoff_hz",
                    )?;
                }
                None => {
                    let fc = self.prefilter_cutoff_hz;
                    if !(fc.is_finite() && fc > 0.0) {
                        return Err(BaselineError::setting(
                            "prefilter_cutoff_hz",
                            format!("must be a positive finite frequency in Hz, found {fc}"),
                        ));
                    }
                }
            }
        }
        self.kalman.validate("kalman")
    }
}

/// The baseline's reconstruction of the test run.
#[derive(Clone, Debug, PartialEq)]
pub struct SonarSlamResult {
    /// Kalman-filtered positions of the test run, n × 3 (NED).
    pub positions: Mat<f64>,
    /// Reconstructed range at each position, looked up in the map, n entries.
    pub ranges: Vec<f64>,
    /// Whether the map's ranges were low-pass filtered.
    pub filtered_map: bool,
}

/// A map of seabed ranges over horizontal position, in a k-d tree on (x, y).
///
/// Points with a non-finite range are left out. Points at exactly the same (x, y) are merged into
/// one with the mean of their ranges (a stationary vehicle would otherwise put many identical
/// points in one k-d tree leaf).
#[derive(Debug)]
pub struct SonarMap {
    tree: KdTree<f64, 2>,
    points: Vec<[f64; 2]>,
    ranges: Vec<f64>,
    filtered: bool,
}

impl SonarMap {
    /// A map from horizontal positions and ranges (`filtered` only records how the ranges were
    /// made). Errors: length mismatch, non-finite position, no finite range.
    pub fn from_points(positions: &[[f64; 2]], ranges: &[f64], filtered: bool) -> Result<SonarMap, BaselineError> {
        if positions.len() != ranges.len() {
            return Err(BaselineError::input(
                "map.ranges",
                None,
                format!("must have one range per position ({}), found {}", positions.len(), ranges.len()),
            ));
        }
        let mut index: HashMap<(u64, u64), usize> = HashMap::new();
        let mut points: Vec<[f64; 2]> = Vec::new();
        let mut sums: Vec<(f64, usize)> = Vec::new();
        for (k, (pt, &r)) in positions.iter().zip(ranges).enumerate() {
            if !(pt[0].is_finite() && pt[1].is_finite()) {
                return Err(BaselineError::input("map.positions", Some(k), "must be finite"));
            }
            if !r.is_finite() {
                continue;
            }
            // +0.0 so that −0.0 and 0.0 are the same key.
            let key = ((pt[0] + 0.0).to_bits(), (pt[1] + 0.0).to_bits());
            match index.get(&key) {
                Some(&i) => {
                    sums[i].0 += r;
                    sums[i].1 += 1;
                }
                None => {
                    index.insert(key, points.len());
                    points.push(*pt);
                    sums.push((r, 1));
                }
            }
        }
        if points.is_empty() {
            return Err(BaselineError::input("map.ranges", None, "no sample has a finite range"));
        }
        let mut tree: KdTree<f64, 2> = KdTree::with_capacity(points.len());
        for (i, pt) in points.iter().enumerate() {
            tree.add(pt, i as u64);
        }
        let ranges = sums.iter().map(|(s, c)| s / *c as f64).collect();
        Ok(SonarMap { tree, points, ranges, filtered })
    }

    /// The map of `map_run`: its Kalman-filtered (x, y) and its ranges, low-passed first when
    /// `settings.prefilter` is set.
    pub fn build(map_run: &Navigation, settings: &SonarSlamSettings) -> Result<SonarMap, BaselineError> {
        settings.validate()?;
        map_run.validate("map_run")?;
        let track = kalman_track(map_run, &settings.kalman)?;
        let ranges = if settings.prefilter {
            let fs = match settings.prefilter_sample_rate_hz {
                Some(fs) => fs,
                None => 1.0 / median_interval(&map_run.time)?,
            };
            LowPassFilter::with_field_names(
                fs,
                settings.prefilter_cutoff_hz,
                "prefilter_sample_rate_hz",
                "prefilter_cutoff_hz",
            )?
            .filtfilt(&map_run.ranges)
        } else {
            map_run.ranges.clone()
        };
        let xy: Vec<[f64; 2]> =
            (0..map_run.len()).map(|k| [track.positions[(k, 0)], track.positions[(k, 1)]]).collect();
        SonarMap::from_points(&xy, &ranges, settings.prefilter)
    }

    /// Number of (merged) map points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether the map is empty (never true for a constructed map).
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Whether the ranges were low-pass filtered.
    pub fn filtered(&self) -> bool {
        self.filtered
    }

    /// The reconstructed range at (x, y) from the `k` nearest map points (k ≥ 1; fewer when the
    /// map is smaller): the nearest range for k = 1; Σ w_i r_i / Σ w_i with w_i = 1/d_i for k > 1,
    /// or the range of a point at distance 0 when there is one.
    pub fn range_at(&self, x: f64, y: f64, k: usize) -> f64 {
        let found = self.tree.nearest_n::<SquaredEuclidean>(&[x, y], k.max(1));
        if found[0].distance == 0.0 || k <= 1 {
            return self.ranges[found[0].item as usize];
        }
        let (mut num, mut den) = (0.0, 0.0);
        for nb in &found {
            let w = 1.0 / nb.distance.sqrt();
            num += w * self.ranges[nb.item as usize];
            den += w;
        }
        num / den
    }
}

fn median_interval(time: &[f64]) -> Result<f64, BaselineError> {
    if time.len() < 2 {
        return Err(BaselineError::input(
            "map_run.time",
            None,
            "needs at least 2 samples to derive the pre-filter sample rate (or set prefilter_sample_rate_hz)",
        ));
    }
    let mut d: Vec<f64> = time.windows(2).map(|w| w[1] - w[0]).collect();
    d.sort_by(|a, b| a.total_cmp(b));
    let m = d.len();
    Ok(if m % 2 == 1 { d[m / 2] } else { 0.5 * (d[m / 2 - 1] + d[m / 2]) })
}

/// Run the baseline: build the map from `map_run`, filter the test run's positions, and look up
/// each position's range in the map.
pub fn sonar_slam(
    map_run: &Navigation,
    test_run: &Navigation,
    settings: &SonarSlamSettings,
) -> Result<SonarSlamResult, BaselineError> {
    settings.validate()?;
    test_run.validate("test_run")?;
    let map = SonarMap::build(map_run, settings)?;
    let track = kalman_track(test_run, &settings.kalman)?;
    let ranges = (0..test_run.len())
        .map(|k| map.range_at(track.positions[(k, 0)], track.positions[(k, 1)], settings.neighbours))
        .collect();
    Ok(SonarSlamResult { positions: track.positions, ranges, filtered_map: map.filtered() })
}
