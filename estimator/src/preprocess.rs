//! Preprocessing of recorded runs, one documented function per step:
//!
//! - **invalid values** ([`flag_non_finite`], [`flag_out_of_range`], [`flag_ranges`]): non-finite
//!   values and ranges ≤ 0 or above a maximum become NaN (missing). Nothing is replaced by a
//!   made-up number (the reference code put 5 there).
//! - **time alignment and resampling** ([`common_span`], [`uniform_times`], [`interpolate`],
//!   [`lowpass_zero_phase`], [`resample`]): streams with their own rates and stamps are brought
//!   to one uniform grid by linear interpolation at the target times, after a zero-phase
//!   (forward–backward) Butterworth low-pass when the target rate is lower than the stream's
//!   (anti-aliasing before decimation). A target time without a valid sample on both sides
//!   within `max_gap_s` is NaN. [`resample_noise_gain`] says how the chain scales white noise,
//!   so that a noise level estimated at a stream's own rate carries over to the resampled one.
//! - **the spectral check** ([`periodogram`], [`spectral_check`]): the frequency below which a
//!   fraction (e.g. 99 %) of a signal's energy lies, and the sample rate that implies
//!   (Nyquist: twice that frequency). The thesis justified 6 Hz this way from the seabed's
//!   spectrum along the track.
//! - **frames and dead reckoning** ([`rotation_body_to_world`], [`euler_from_rotation`],
//!   [`ned_to_enu`], [`enu_to_ned`], [`attitude_ned_to_enu`], [`dead_reckon`]):
//!   ZYX Euler angles (R = Rz(yaw)·Ry(pitch)·Rx(roll), body → world), NED ↔ ENU (REP-103/105),
//!   and p_{k+1} = p_k + R_k v_k Δt_k from body velocities and attitude.
//!
//! Time series are `&[f64]` with NaN for missing values; 3-vectors are `[f64; 3]`.

use thiserror::Error;

/// A 3-vector.
pub type Vec3 = [f64; 3];
/// A 3×3 matrix, rows.
pub type Mat3 = [[f64; 3]; 3];

/// Preprocessing input that cannot be used.
#[derive(Clone, Debug, PartialEq, Error)]
pub enum PreprocessError {
    /// Two inputs that must have the same length do not.
    #[error("`{field}` must have {expected} entries, found {found}")]
    Length { field: String, expected: usize, found: usize },
    /// Not enough (valid) samples.
    #[error("`{field}`: needs at least {needed} valid samples, found {found}")]
    TooFewSamples { field: String, needed: usize, found: usize },
    /// Any other invalid value.
    #[error("`{field}`: {reason}")]
    Invalid { field: String, reason: String },
}

impl PreprocessError {
    fn invalid(field: &str, reason: impl Into<String>) -> Self {
        PreprocessError::Invalid { field: field.into(), reason: reason.into() }
    }
    /// The field the error is about.
    pub fn field(&self) -> &str {
        match self {
            PreprocessError::Length { field, .. }
            | PreprocessError::TooFewSamples { field, .. }
            | PreprocessError::Invalid { field, .. } => field,
        }
    }
}

fn check_len(field: &str, expected: usize, found: usize) -> Result<(), PreprocessError> {
    if expected != found {
        return Err(PreprocessError::Length { field: field.into(), expected, found });
    }
    Ok(())
}

/// Check that `t` is finite and strictly increasing.
pub fn check_times(t: &[f64], field: &str) -> Result<(), PreprocessError> {
    for (k, v) in t.iter().enumerate() {
        if !v.is_finite() {
            return Err(PreprocessError::invalid(&format!("{field}[{k}]"), "time must be finite"));
        }
    }
    for (k, w) in t.windows(2).enumerate() {
        if !(w[1] > w[0]) {
            return Err(PreprocessError::invalid(&format!("{field}[{}]", k + 1), "times must be strictly increasing"));
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Invalid values
// ---------------------------------------------------------------------------------------------

/// Mark non-finite values (±Inf, NaN) as missing (NaN). Returns how many were non-finite.
pub fn flag_non_finite(values: &mut [f64]) -> usize {
    let mut n = 0;
    for v in values.iter_mut() {
        if !v.is_finite() {
            *v = f64::NAN;
            n += 1;
        }
    }
    n
}

/// Mark values outside `(min_exclusive, max_inclusive]`, and non-finite values, as missing.
/// Returns how many values are missing afterwards.
pub fn flag_out_of_range(values: &mut [f64], min_exclusive: f64, max_inclusive: f64) -> usize {
    let mut n = 0;
    for v in values.iter_mut() {
        if !(v.is_finite() && *v > min_exclusive && *v <= max_inclusive) {
            *v = f64::NAN;
            n += 1;
        }
    }
    n
}

/// Mark ranges ≤ 0, above `max_range`, or non-finite (no return: `+Inf`) as missing.
/// Returns how many are missing afterwards.
pub fn flag_ranges(ranges: &mut [f64], max_range: f64) -> usize {
    flag_out_of_range(ranges, 0.0, max_range)
}

// ---------------------------------------------------------------------------------------------
// Time alignment and resampling
// ---------------------------------------------------------------------------------------------

/// The intersection of time spans `(start, end)`; `None` when it is empty.
pub fn common_span(spans: &[(f64, f64)]) -> Option<(f64, f64)> {
    let start = spans.iter().map(|s| s.0).fold(f64::NEG_INFINITY, f64::max);
    let end = spans.iter().map(|s| s.1).fold(f64::INFINITY, f64::min);
    (!spans.is_empty() && start.is_finite() && end.is_finite() && end >= start).then_some((start, end))
}

/// Uniform sample times `start + k/rate_hz` for every k with the time ≤ `end` (+1e-9 s).
pub fn uniform_times(start: f64, end: f64, rate_hz: f64) -> Result<Vec<f64>, PreprocessError> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(PreprocessError::invalid("rate_hz", "must be a positive number of Hz"));
    }
    if !(start.is_finite() && end.is_finite() && end >= start) {
        return Err(PreprocessError::invalid("span", format!("[{start}, {end}] is not a finite, ordered interval")));
    }
    let n = ((end - start) * rate_hz + 1e-9).floor() as usize + 1;
    Ok((0..n).map(|k| start + k as f64 / rate_hz).collect())
}

/// The median spacing of `t` (NaN for fewer than two times).
pub fn median_interval(t: &[f64]) -> f64 {
    let mut d: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).filter(|d| d.is_finite()).collect();
    if d.is_empty() {
        return f64::NAN;
    }
    d.sort_by(|a, b| a.total_cmp(b));
    let m = d.len() / 2;
    if d.len() % 2 == 1 { d[m] } else { 0.5 * (d[m - 1] + d[m]) }
}

/// Linear interpolation of `values` (at times `t`, NaN = missing) at `targets`.
///
/// For each target τ, the valid samples a (latest with t_a ≤ τ) and b (earliest with t_b ≥ τ)
/// are used; the result is NaN when either does not exist or when t_b − t_a > `max_gap_s`
/// (a target inside a long gap, or outside the stream's span). A target equal to a valid
/// sample's time gets that sample. `t` must be strictly increasing.
pub fn interpolate(t: &[f64], values: &[f64], targets: &[f64], max_gap_s: f64) -> Result<Vec<f64>, PreprocessError> {
    check_len("values", t.len(), values.len())?;
    check_times(t, "t")?;
    let valid: Vec<usize> = (0..t.len()).filter(|&i| values[i].is_finite()).collect();
    let mut out = Vec::with_capacity(targets.len());
    let mut j = 0usize; // first valid index with t > τ (advances for sorted targets)
    let mut prev_tau = f64::NEG_INFINITY;
    for &tau in targets {
        if !tau.is_finite() {
            out.push(f64::NAN);
            continue;
        }
        if tau < prev_tau {
            j = 0;
        }
        prev_tau = tau;
        while j < valid.len() && t[valid[j]] <= tau {
            j += 1;
        }
        // valid[j-1] has t ≤ τ, valid[j] has t > τ.
        let v = if j > 0 && t[valid[j - 1]] == tau {
            values[valid[j - 1]]
        } else if j > 0 && j < valid.len() {
            let (a, b) = (valid[j - 1], valid[j]);
            let (ta, tb) = (t[a], t[b]);
            if tb - ta > max_gap_s {
                f64::NAN
            } else {
                let w = (tau - ta) / (tb - ta);
                values[a] + w * (values[b] - values[a])
            }
        } else {
            f64::NAN
        };
        out.push(v);
    }
    Ok(out)
}

/// Zero-phase low-pass (Butterworth of `order`, forward and backward, as MATLAB's `filtfilt`)
/// with cutoff `cutoff_hz`, applied separately to each run of consecutive valid samples whose
/// spacing stays within 1.5× the median spacing (the sample rate is 1/median spacing). Missing
/// values stay missing. Each run has the line through its end points removed before filtering
/// (and added back), and is padded by odd reflection over max(3·order, 3·fs/cutoff) samples
/// (at most its length − 2), which keeps ramps exact and edge transients small. Runs of
/// 3·order + 1 samples or fewer are too short for the padding and are returned unfiltered. A cutoff at or above 0.95 of the Nyquist frequency
/// returns the input unchanged.
pub fn lowpass_zero_phase(t: &[f64], values: &[f64], cutoff_hz: f64, order: usize) -> Result<Vec<f64>, PreprocessError> {
    check_len("values", t.len(), values.len())?;
    check_times(t, "t")?;
    if !(cutoff_hz.is_finite() && cutoff_hz > 0.0) {
        return Err(PreprocessError::invalid("cutoff_hz", "must be a positive number of Hz"));
    }
    if order == 0 {
        return Err(PreprocessError::invalid("order", "must be at least 1"));
    }
    let mut out = values.to_vec();
    let dt = median_interval(t);
    if !dt.is_finite() {
        return Ok(out);
    }
    let fs = 1.0 / dt;
    if cutoff_hz >= 0.95 * fs / 2.0 {
        return Ok(out);
    }
    let filter = butterworth::Filter::new(order, fs, butterworth::Cutoff::LowPass(cutoff_hz))
        .map_err(|e| PreprocessError::invalid("cutoff_hz", format!("{e:?}")))?;
    let pad = 3 * order;
    let mut k = 0;
    while k < t.len() {
        if !values[k].is_finite() {
            k += 1;
            continue;
        }
        let mut e = k + 1;
        while e < t.len() && values[e].is_finite() && t[e] - t[e - 1] <= 1.5 * dt {
            e += 1;
        }
        let len = e - k;
        if len > pad + 1 {
            // Remove the line through the run's end points (a line passes a zero-phase low-pass
            // unchanged, so this only removes the edge transients) and pad by odd reflection
            // over about three time constants of the filter.
            let (a, b) = (values[k], values[e - 1]);
            let (ta, tb) = (t[k], t[e - 1]);
            let line = |i: usize| a + (b - a) * (t[k + i] - ta) / (tb - ta);
            let seg: Vec<f64> = (0..len).map(|i| values[k + i] - line(i)).collect();
            let long_pad = ((3.0 * fs / cutoff_hz).ceil() as usize).max(pad).min(len - 2);
            let f = filter
                .bidirectional_with_padding(&seg, long_pad)
                .map_err(|e| PreprocessError::invalid("values", format!("{e:?}")))?;
            for i in 0..len {
                out[k + i] = f[i] + line(i);
            }
        }
        k = e;
    }
    Ok(out)
}

/// How to resample a stream.
#[derive(Clone, Debug, PartialEq)]
pub struct ResampleOptions {
    /// Target rate, Hz (the rate of the `targets` grid).
    pub rate_hz: f64,
    /// Longest gap (s) between valid samples across which to interpolate.
    pub max_gap_s: f64,
    /// Low-pass before decimating (default true).
    pub anti_alias: bool,
    /// Butterworth order of the anti-aliasing filter (default 4).
    pub filter_order: usize,
    /// Cutoff as a fraction of the target Nyquist frequency rate_hz/2 (default 0.8).
    pub cutoff_fraction: f64,
}

impl ResampleOptions {
    /// Defaults at `rate_hz`: 2 s maximal gap, anti-aliasing on, order 4, cutoff 0.8·Nyquist.
    pub fn new(rate_hz: f64) -> Self {
        ResampleOptions { rate_hz, max_gap_s: 2.0, anti_alias: true, filter_order: 4, cutoff_fraction: 0.8 }
    }
}

/// Resample one signal to `targets` (a grid at `options.rate_hz`): when decimating (the
/// stream's rate, 1/median spacing, above 1.05·rate_hz) the anti-aliasing zero-phase low-pass
/// at `cutoff_fraction·rate_hz/2` ([`lowpass_zero_phase`]), then [`interpolate`].
pub fn resample(t: &[f64], values: &[f64], targets: &[f64], options: &ResampleOptions) -> Result<Vec<f64>, PreprocessError> {
    if !(options.rate_hz.is_finite() && options.rate_hz > 0.0) {
        return Err(PreprocessError::invalid("rate_hz", "must be a positive number of Hz"));
    }
    if !(options.max_gap_s > 0.0) {
        return Err(PreprocessError::invalid("max_gap_s", "must be positive"));
    }
    if !(options.cutoff_fraction > 0.0 && options.cutoff_fraction <= 1.0) {
        return Err(PreprocessError::invalid("cutoff_fraction", "must be in (0, 1]"));
    }
    // Only when decimating: a stream at (about) the target rate or slower is not filtered.
    let source_rate = 1.0 / median_interval(t);
    let filtered = if options.anti_alias && source_rate.is_finite() && source_rate > 1.05 * options.rate_hz {
        lowpass_zero_phase(t, values, options.cutoff_fraction * options.rate_hz / 2.0, options.filter_order)?
    } else {
        values.to_vec()
    };
    interpolate(t, &filtered, targets, options.max_gap_s)
}

/// How [`resample`] scales white noise: the RMS of its output over the RMS of its input when the
/// input is white Gaussian noise on the stream's own time stamps, with missing samples (NaN in
/// `mask`) at the same places. Measured over `draws` seeded draws (ChaCha8 from `seed`): a Monte
/// Carlo estimate (relative error about 1/√(2·draws·n_targets)) of the gain of whatever filter,
/// padding, gaps and interpolation `options` imply; deterministic. NaN when no output is finite.
///
/// Use: a noise level estimated on a stream at its own rate, times this gain, is the noise level
/// of the resampled stream (the anti-aliasing low-pass removes the noise above its cutoff; for a
/// 4th-order zero-phase Butterworth at f_c on a stream at f_s the gain is about
/// √(0.898 · f_c / (f_s / 2))).
pub fn resample_noise_gain(
    t: &[f64],
    mask: &[f64],
    targets: &[f64],
    options: &ResampleOptions,
    draws: usize,
    seed: u64,
) -> Result<f64, PreprocessError> {
    use rand::{Rng, SeedableRng};
    check_len("mask", t.len(), mask.len())?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mean_square = |v: &[f64]| {
        let (s, n) = v.iter().filter(|x| x.is_finite()).fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
        (s, n)
    };
    let (mut sum_in, mut n_in, mut sum_out, mut n_out) = (0.0, 0usize, 0.0, 0usize);
    for _ in 0..draws.max(1) {
        let noise: Vec<f64> = mask
            .iter()
            .map(|m| if m.is_finite() { rng.sample::<f64, _>(rand_distr::StandardNormal) } else { f64::NAN })
            .collect();
        let (s, n) = mean_square(&noise);
        (sum_in, n_in) = (sum_in + s, n_in + n);
        let (s, n) = mean_square(&resample(t, &noise, targets, options)?);
        (sum_out, n_out) = (sum_out + s, n_out + n);
    }
    // The ratio of the output's to the draws' own mean square, so that an identity chain has
    // gain exactly 1 whatever the draws.
    Ok(if n_in > 0 && n_out > 0 && sum_in > 0.0 { ((sum_out / n_out as f64) / (sum_in / n_in as f64)).sqrt() } else { f64::NAN })
}

/// Unwrap angles (rad): add multiples of 2π so consecutive valid values differ by less than π.
/// NaN stays NaN (the next valid value is unwrapped against the last valid one).
pub fn unwrap_angles(angles: &[f64]) -> Vec<f64> {
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut out = Vec::with_capacity(angles.len());
    let mut last: Option<f64> = None;
    for &a in angles {
        if !a.is_finite() {
            out.push(f64::NAN);
            continue;
        }
        let v = match last {
            Some(l) => a + two_pi * ((l - a) / two_pi).round(),
            None => a,
        };
        last = Some(v);
        out.push(v);
    }
    out
}

/// Wrap an angle to (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let w = a - two_pi * (a / two_pi).round();
    if w <= -std::f64::consts::PI { w + two_pi } else { w }
}

// ---------------------------------------------------------------------------------------------
// Spectral check
// ---------------------------------------------------------------------------------------------

/// What to remove before the periodogram.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Detrend {
    /// Nothing.
    None,
    /// The mean (default).
    #[default]
    Mean,
    /// A least-squares straight line (e.g. a sloping seabed).
    Linear,
}

/// A one-sided periodogram.
#[derive(Clone, Debug, PartialEq)]
pub struct Periodogram {
    /// Frequencies k·fs/n, k = 0 .. ⌊n/2⌋, Hz.
    pub frequencies: Vec<f64>,
    /// Power |X_k|²/n at those frequencies, doubled for 0 < k < n/2 (one-sided), so that
    /// Σ power = Σ x² (Parseval).
    pub power: Vec<f64>,
}

/// The one-sided periodogram of `values` sampled at `rate_hz`, after `detrend`.
/// Values must be finite (use the longest run of valid samples of a signal with gaps).
/// Exact DFT (O(n²)), adequate for the few thousand samples of a run.
pub fn periodogram(values: &[f64], rate_hz: f64, detrend: Detrend) -> Result<Periodogram, PreprocessError> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(PreprocessError::invalid("rate_hz", "must be a positive number of Hz"));
    }
    if let Some(k) = values.iter().position(|v| !v.is_finite()) {
        return Err(PreprocessError::invalid(&format!("values[{k}]"), "must be finite (missing values are not allowed here)"));
    }
    let n = values.len();
    if n < 4 {
        return Err(PreprocessError::TooFewSamples { field: "values".into(), needed: 4, found: n });
    }
    let x = detrended(values, detrend);
    let (cos_t, sin_t): (Vec<f64>, Vec<f64>) = (0..n)
        .map(|m| {
            let a = 2.0 * std::f64::consts::PI * m as f64 / n as f64;
            (a.cos(), a.sin())
        })
        .unzip();
    let half = n / 2;
    let mut frequencies = Vec::with_capacity(half + 1);
    let mut power = Vec::with_capacity(half + 1);
    for k in 0..=half {
        let (mut re, mut im) = (0.0, 0.0);
        let mut idx = 0usize;
        for &xj in &x {
            re += xj * cos_t[idx];
            im -= xj * sin_t[idx];
            idx += k;
            if idx >= n {
                idx -= n;
            }
        }
        let mut p = (re * re + im * im) / n as f64;
        if k != 0 && !(n % 2 == 0 && k == half) {
            p *= 2.0;
        }
        frequencies.push(k as f64 * rate_hz / n as f64);
        power.push(p);
    }
    Ok(Periodogram { frequencies, power })
}

fn detrended(values: &[f64], detrend: Detrend) -> Vec<f64> {
    let n = values.len() as f64;
    match detrend {
        Detrend::None => values.to_vec(),
        Detrend::Mean => {
            let m = values.iter().sum::<f64>() / n;
            values.iter().map(|v| v - m).collect()
        }
        Detrend::Linear => {
            let tm = (n - 1.0) / 2.0;
            let ym = values.iter().sum::<f64>() / n;
            let (mut sxy, mut sxx) = (0.0, 0.0);
            for (i, v) in values.iter().enumerate() {
                let d = i as f64 - tm;
                sxy += d * (v - ym);
                sxx += d * d;
            }
            let slope = if sxx > 0.0 { sxy / sxx } else { 0.0 };
            values.iter().enumerate().map(|(i, v)| v - ym - slope * (i as f64 - tm)).collect()
        }
    }
}

/// The spectral check's result.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SpectralReport {
    /// Rate of the analysed signal, Hz.
    pub sample_rate_hz: f64,
    /// Samples analysed.
    pub samples: usize,
    /// Requested energy fraction (e.g. 0.99).
    pub energy_fraction: f64,
    /// Smallest frequency f with the energy at frequencies ≤ f at least `energy_fraction` of the
    /// total (after detrending; the DC bin excluded), Hz.
    pub cutoff_hz: f64,
    /// The minimum sample rate that keeps that band: 2·cutoff (Nyquist), Hz.
    pub min_sample_rate_hz: f64,
    /// Frequency of the largest non-DC bin, Hz.
    pub peak_hz: f64,
    /// Total energy Σ x² of the detrended signal.
    pub total_energy: f64,
    /// Frequency resolution fs/n, Hz.
    pub resolution_hz: f64,
}

/// The spectral check: periodogram of `values` (at `rate_hz`, after `detrend`), the frequency
/// below which `energy_fraction` of the energy lies, and the implied minimum sample rate.
/// A signal with no energy after detrending (constant) gives cutoff 0.
pub fn spectral_check(
    values: &[f64],
    rate_hz: f64,
    energy_fraction: f64,
    detrend: Detrend,
) -> Result<SpectralReport, PreprocessError> {
    if !(energy_fraction > 0.0 && energy_fraction <= 1.0) {
        return Err(PreprocessError::invalid("energy_fraction", "must be in (0, 1]"));
    }
    let p = periodogram(values, rate_hz, detrend)?;
    let ac: f64 = p.power.iter().skip(1).sum();
    let total: f64 = p.power.iter().sum();
    let mut cutoff = 0.0;
    let mut peak = (0.0, 0.0);
    if ac > 0.0 {
        let mut cum = 0.0;
        cutoff = *p.frequencies.last().unwrap();
        let mut found = false;
        for k in 1..p.power.len() {
            cum += p.power[k];
            if !found && cum >= energy_fraction * ac * (1.0 - 1e-12) {
                cutoff = p.frequencies[k];
                found = true;
            }
            if p.power[k] > peak.1 {
                peak = (p.frequencies[k], p.power[k]);
            }
        }
    }
    Ok(SpectralReport {
        sample_rate_hz: rate_hz,
        samples: values.len(),
        energy_fraction,
        cutoff_hz: cutoff,
        min_sample_rate_hz: 2.0 * cutoff,
        peak_hz: peak.0,
        total_energy: total,
        resolution_hz: rate_hz / values.len() as f64,
    })
}

/// The longest run of consecutive finite values: `(start, end)` with `values[start..end]` all
/// finite (`(0, 0)` when there is none).
pub fn longest_valid_run(values: &[f64]) -> (usize, usize) {
    let mut best = (0, 0);
    let mut k = 0;
    while k < values.len() {
        if !values[k].is_finite() {
            k += 1;
            continue;
        }
        let mut e = k;
        while e < values.len() && values[e].is_finite() {
            e += 1;
        }
        if e - k > best.1 - best.0 {
            best = (k, e);
        }
        k = e;
    }
    best
}

// ---------------------------------------------------------------------------------------------
// Frames and dead reckoning
// ---------------------------------------------------------------------------------------------

/// Rotation body → world from ZYX Euler angles: R = Rz(yaw)·Ry(pitch)·Rx(roll), so that
/// v_world = R v_body. (NED world with FRD body, or ENU with FLU, consistently.)
pub fn rotation_body_to_world(roll: f64, pitch: f64, yaw: f64) -> Mat3 {
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sy, cy) = yaw.sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// ZYX Euler angles [roll, pitch, yaw] of a rotation (inverse of [`rotation_body_to_world`];
/// pitch in [−π/2, π/2]).
pub fn euler_from_rotation(r: &Mat3) -> Vec3 {
    let pitch = (-r[2][0]).clamp(-1.0, 1.0).asin();
    let roll = r[2][1].atan2(r[2][2]);
    let yaw = r[1][0].atan2(r[0][0]);
    [roll, pitch, yaw]
}

/// R v.
pub fn rotate(r: &Mat3, v: Vec3) -> Vec3 {
    [
        r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
        r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
        r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2],
    ]
}

fn matmul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// A world vector from NED (north, east, down) to ENU (east, north, up). Its own inverse.
pub fn ned_to_enu(v: Vec3) -> Vec3 {
    [v[1], v[0], -v[2]]
}

/// A world vector from ENU to NED (the same swap as [`ned_to_enu`]).
pub fn enu_to_ned(v: Vec3) -> Vec3 {
    ned_to_enu(v)
}

/// Attitude [roll, pitch, yaw] of an FRD body in a NED world to that of the FLU body in the ENU
/// world (REP-103/105): R_enu←flu = T·R_ned←frd·F with T the NED↔ENU swap and F = diag(1, −1, −1).
/// Roll and pitch change sign conventions accordingly, yaw_enu = π/2 − yaw_ned. Its own inverse
/// ([`attitude_enu_to_ned`]).
pub fn attitude_ned_to_enu(attitude: Vec3) -> Vec3 {
    let t: Mat3 = [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]];
    let f: Mat3 = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
    let r = rotation_body_to_world(attitude[0], attitude[1], attitude[2]);
    euler_from_rotation(&matmul(&matmul(&t, &r), &f))
}

/// Attitude of an FLU body in ENU to FRD in NED (the same transformation as
/// [`attitude_ned_to_enu`]).
pub fn attitude_enu_to_ned(attitude: Vec3) -> Vec3 {
    attitude_ned_to_enu(attitude)
}

/// A dead-reckoned track.
#[derive(Clone, Debug, PartialEq)]
pub struct DeadReckoning {
    /// p_k at the input times (NaN from the step where the track was lost).
    pub positions: Vec<Vec3>,
    /// World velocity R_k v_k used for each step (interpolated across short gaps; NaN where none).
    pub world_velocity: Vec<Vec3>,
    /// Index of the first position that could not be computed (a gap longer than `max_gap_s`,
    /// or missing data at the start), if any.
    pub lost_at: Option<usize>,
}

/// Dead reckoning p_{k+1} = p_k + R_k v_k (t_{k+1} − t_k), p_0 = `initial`, from body velocities
/// `velocity_body[k]` and attitudes `attitude[k]` = [roll, pitch, yaw] given at the same times
/// `t` (interpolate the attitude to the velocity times first).
///
/// Gaps: a step whose velocity or attitude is missing uses the world velocity linearly
/// interpolated between the nearest valid steps before and after, if those are at most
/// `max_gap_s` apart; otherwise the position is unknown from there on (NaN, and `lost_at` says
/// where): a dead-reckoned track cannot be re-anchored without an absolute fix.
pub fn dead_reckon(
    t: &[f64],
    velocity_body: &[Vec3],
    attitude: &[Vec3],
    initial: Vec3,
    max_gap_s: f64,
) -> Result<DeadReckoning, PreprocessError> {
    check_len("velocity_body", t.len(), velocity_body.len())?;
    check_len("attitude", t.len(), attitude.len())?;
    check_times(t, "t")?;
    if initial.iter().any(|v| !v.is_finite()) {
        return Err(PreprocessError::invalid("initial", "initial position must be finite"));
    }
    let n = t.len();
    let mut vw: Vec<Vec3> = (0..n)
        .map(|k| {
            let (v, a) = (velocity_body[k], attitude[k]);
            if v.iter().chain(a.iter()).all(|x| x.is_finite()) {
                rotate(&rotation_body_to_world(a[0], a[1], a[2]), v)
            } else {
                [f64::NAN; 3]
            }
        })
        .collect();
    let valid: Vec<bool> = vw.iter().map(|v| v[0].is_finite()).collect();
    // Interpolate the world velocity across short gaps.
    let mut k = 0;
    while k < n {
        if valid[k] {
            k += 1;
            continue;
        }
        let mut e = k;
        while e < n && !valid[e] {
            e += 1;
        }
        if k > 0 && e < n && t[e] - t[k - 1] <= max_gap_s {
            let (a, b) = (k - 1, e);
            for j in k..e {
                let w = (t[j] - t[a]) / (t[b] - t[a]);
                for c in 0..3 {
                    vw[j][c] = vw[a][c] + w * (vw[b][c] - vw[a][c]);
                }
            }
        }
        k = e;
    }
    let mut positions = Vec::with_capacity(n);
    let mut lost_at = None;
    if n > 0 {
        positions.push(initial);
    }
    for k in 0..n.saturating_sub(1) {
        let p = positions[k];
        let v = vw[k];
        if lost_at.is_none() && !v[0].is_finite() {
            lost_at = Some(k + 1);
        }
        if lost_at.is_some() {
            positions.push([f64::NAN; 3]);
        } else {
            let dt = t[k + 1] - t[k];
            positions.push([p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt]);
        }
    }
    Ok(DeadReckoning { positions, world_velocity: vw, lost_at })
}
