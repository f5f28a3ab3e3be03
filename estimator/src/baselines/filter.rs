//! 4th-order Butterworth low-pass with zero-phase forward-backward filtering (MATLAB's
//! `filtfilt`), as the thesis applied to the sonar ranges before building the SLAM map.
//!
//! The filter is designed by the `butterworth` crate (bilinear transform with pre-warping, as
//! `scipy.signal.butter`) and applied forwards and backwards, so the phase cancels and the
//! magnitude response is squared: the filtfilt amplitude gain at frequency f is
//! |H(f)|² = 1 / (1 + Ω^8) with Ω = tan(πf/f_s) / tan(πf_c/f_s) (so −6 dB at the cutoff, and
//! 48 dB per octave well above it). See [`filtfilt_gain`].
//!
//! **Gaps.** Non-finite samples (NaN, ±∞) are gaps: each maximal run of finite samples is
//! filtered on its own, and gap positions are NaN in the output. Each run is padded at both ends
//! by odd reflection of 3·order = 12 samples (MATLAB's choice), fewer for runs of 12 samples or
//! less (`len − 1`; a run of one sample is returned unchanged, as the filter's DC gain is 1).

use butterworth::{Cutoff, Filter};

use super::BaselineError;

/// Order of the Butterworth low-pass.
pub const ORDER: usize = 4;

/// A validated 4th-order Butterworth low-pass applied with zero phase.
#[derive(Clone, Debug)]
pub struct LowPassFilter {
    filter: Filter,
    sample_rate_hz: f64,
    cutoff_hz: f64,
}

impl LowPassFilter {
    /// A 4th-order low-pass with cutoff `cutoff_hz` for data sampled at `sample_rate_hz`.
    /// Errors: `sample_rate_hz` not finite and positive; `cutoff_hz` not in (0, f_s/2).
    pub fn new(sample_rate_hz: f64, cutoff_hz: f64) -> Result<Self, BaselineError> {
        Self::with_field_names(sample_rate_hz, cutoff_hz, "sample_rate_hz", "cutoff_hz")
    }

    /// [`LowPassFilter::new`] with the setting names to report in errors.
    pub(crate) fn with_field_names(
        sample_rate_hz: f64,
        cutoff_hz: f64,
        rate_field: &str,
        cutoff_field: &str,
    ) -> Result<Self, BaselineError> {
        if !(sample_rate_hz.is_finite() && sample_rate_hz > 0.0) {
            return Err(BaselineError::setting(
                rate_field,
                format!("must be a positive finite sample rate in Hz, found {sample_rate_hz}"),
            ));
        }
        if !(cutoff_hz.is_finite() && cutoff_hz > 0.0 && cutoff_hz < 0.5 * sample_rate_hz) {
            return Err(BaselineError::setting(
                cutoff_field,
                format!(
                    "must satisfy 0 < cutoff < sample_rate/2 = {} Hz (Nyquist), found {cutoff_hz}",
                    0.5 * sample_rate_hz
                ),
            ));
        }
        let filter = Filter::new(ORDER, sample_rate_hz, Cutoff::LowPass(cutoff_hz))
            .map_err(|e| BaselineError::setting(cutoff_field, format!("filter design failed: {e}")))?;
        Ok(LowPassFilter { filter, sample_rate_hz, cutoff_hz })
    }

    /// Sample rate f_s in Hz.
    pub fn sample_rate_hz(&self) -> f64 {
        self.sample_rate_hz
    }

    /// Cutoff f_c in Hz.
    pub fn cutoff_hz(&self) -> f64 {
        self.cutoff_hz
    }

    /// Zero-phase filtered copy of `data`; gaps (non-finite samples) are NaN in the output and
    /// split the data into runs filtered separately.
    pub fn filtfilt(&self, data: &[f64]) -> Vec<f64> {
        let mut out = vec![f64::NAN; data.len()];
        let mut k = 0;
        while k < data.len() {
            if !data[k].is_finite() {
                k += 1;
                continue;
            }
            let start = k;
            while k < data.len() && data[k].is_finite() {
                k += 1;
            }
            let run = &data[start..k];
            let filtered = self.filtfilt_run(run);
            out[start..k].copy_from_slice(&filtered);
        }
        out
    }

    fn filtfilt_run(&self, run: &[f64]) -> Vec<f64> {
        if run.len() == 1 {
            return run.to_vec();
        }
        let padding = (3 * ORDER).min(run.len() - 1);
        self.filter.bidirectional_with_padding(&run.to_vec(), padding).expect("padding < run length is always accepted")
    }

    /// The theoretical filtfilt gain at `frequency_hz` ([`filtfilt_gain`] for this filter).
    pub fn gain(&self, frequency_hz: f64) -> f64 {
        filtfilt_gain(frequency_hz, self.sample_rate_hz, self.cutoff_hz)
    }
}

/// Zero-phase low-pass of `data` (4th-order Butterworth, forward-backward); see the module
/// documentation for gaps and edges.
pub fn lowpass_filtfilt(data: &[f64], sample_rate_hz: f64, cutoff_hz: f64) -> Result<Vec<f64>, BaselineError> {
    Ok(LowPassFilter::new(sample_rate_hz, cutoff_hz)?.filtfilt(data))
}

/// Steady-state amplitude gain of the forward-backward 4th-order Butterworth low-pass at
/// frequency f (0 ≤ f < f_s/2): 1 / (1 + Ω^8), Ω = tan(πf/f_s) / tan(πf_c/f_s).
pub fn filtfilt_gain(frequency_hz: f64, sample_rate_hz: f64, cutoff_hz: f64) -> f64 {
    let pi = std::f64::consts::PI;
    let omega = (pi * frequency_hz / sample_rate_hz).tan() / (pi * cutoff_hz / sample_rate_hz).tan();
    1.0 / (1.0 + omega.powi(2 * ORDER as i32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_settings_name_the_field() {
        for (fs, fc, field) in [
            (0.0, 1.0, "sample_rate_hz"),
            (f64::NAN, 1.0, "sample_rate_hz"),
            (-10.0, 1.0, "sample_rate_hz"),
            (10.0, 0.0, "cutoff_hz"),
            (10.0, 5.0, "cutoff_hz"),
            (10.0, 7.0, "cutoff_hz"),
            (10.0, f64::INFINITY, "cutoff_hz"),
        ] {
            let e = LowPassFilter::new(fs, fc).unwrap_err();
            assert_eq!(e.field(), field, "fs={fs} fc={fc}: {e}");
        }
    }

    #[test]
    fn constant_and_short_runs_pass_unchanged() {
        let f = LowPassFilter::new(10.0, 1.0).unwrap();
        for len in [1usize, 2, 3, 12, 13, 40] {
            let data = vec![2.5; len];
            let out = f.filtfilt(&data);
            for v in out {
                assert!((v - 2.5).abs() < 1e-12, "len {len}: {v}");
            }
        }
    }

    #[test]
    fn gaps_stay_nan_and_split_the_runs() {
        let f = LowPassFilter::new(10.0, 1.0).unwrap();
        let mut data: Vec<f64> = (0..60).map(|k| if k < 30 { 1.0 } else { 5.0 }).collect();
        data[30] = f64::NAN;
        data[45] = f64::INFINITY;
        let out = f.filtfilt(&data);
        assert!(out[30].is_nan() && out[45].is_nan());
        // The runs are filtered separately, so the step at the gap does not leak across it.
        assert!(out[..30].iter().all(|v| (v - 1.0).abs() < 1e-12));
        assert!(out[31..60].iter().enumerate().all(|(i, v)| i + 31 == 45 || (v - 5.0).abs() < 1e-12));
    }
}
