//! `sdpgd seabed-stats`: along-track relief statistics of the simulator's seabeds against a
//! folder of recordings (issue 17, "Simulated seabeds that look like the thesis' seabeds").
//!
//! ## The statistics
//!
//! For one run, the **profile** is the noise-free range of the depth beam (`ranges` column 0,
//! the thesis' `dvl_sonar0`; the run's `ground_truth.ranges` when it has them, else its
//! `ranges`) as a function of the distance travelled along track (cumulative horizontal path
//! length of `ground_truth.position`, interpolated linearly at the range times):
//!
//! 1. **resampled** every [`SPACING`] = 0.05 m by linear interpolation between valid samples;
//!    missing ranges are left out, and a gap of more than [`MAX_GAP`] along track between
//!    valid samples splits the profile into segments (no interpolation across it, no lag pair
//!    spans it);
//! 2. **detrended**: one least-squares line in the along-track distance over all segments is
//!    subtracted (the mean seabed slope and a slow change of the vehicle's depth are not
//!    relief);
//! 3. **relief std** σ_z: the root mean square of the detrended profile, m;
//! 4. **semivariogram** γ(h) = ½ · mean over pairs at lag h of (z(s + h) − z(s))², and the
//!    **γ-ratio** sqrt(γ(h) / σ_z²) at h = 0.5 m and 2 m ([`LAGS`]): 0 for a profile that does
//!    not change over h, about 1 for one that is uncorrelated over h (its shape, free of its
//!    amplitude).
//!
//! Statistics of a level are the means over its runs. Recorded runs are grouped by the
//! manifest's `seabed` column (or the file names; [`crate::validate::recordings`]) and read
//! with the service's importer ([`crate::validate::import_recording`], the same options as
//! `sdpgd validate`); a level is the number in the label (`D7` → 7). Simulated runs are
//! `sdpgd simulate --mission straight --distortion D --noise 0 --seed s` for the seeds
//! `1..=seeds` (the run seed is the seabed seed, as that command does), one run per seed.
//!
//! [`check`] compares a simulated level with a recorded one against the tolerances of the
//! issue: relief std within ±[`STD_TOLERANCE`] (relative), each γ-ratio within
//! ±[`GAMMA_TOLERANCE`] (absolute).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, anyhow, bail};
use sdpgd_server::runs::{Run, Stream};
use serde::{Deserialize, Serialize};

use crate::sim::seabed::{MAX_DISTORTION, SeabedParams};
use crate::sim::sensors::SensorParams;
use crate::sim::{SimConfig, simulate};
use crate::validate::{Recording, import_recording, recordings};

/// Resampling step along track, m.
pub const SPACING: f64 = 0.05;
/// Largest along-track gap between valid range samples bridged by interpolation, m.
pub const MAX_GAP: f64 = 1.0;
/// Lags of the γ-ratio, m.
pub const LAGS: [f64; 2] = [0.5, 2.0];
/// Relative tolerance of the relief std.
pub const STD_TOLERANCE: f64 = 0.25;
/// Absolute tolerance of each γ-ratio.
pub const GAMMA_TOLERANCE: f64 = 0.15;

/// Along-track statistics of one profile.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProfileStats {
    /// Resampled points over all segments.
    pub points: usize,
    /// Along-track length covered by the segments, m.
    pub length: f64,
    /// RMS of the detrended profile, m.
    pub relief_std: f64,
    /// sqrt(γ(h) / σ_z²) at each of [`LAGS`] (NaN when no pair is that far apart).
    pub gamma_ratio: Vec<f64>,
}

/// The along-track profile of a run: segments of detrended ranges every [`SPACING`] m.
pub fn along_track_profile(run: &Run) -> anyhow::Result<Vec<Vec<f64>>> {
    let gt = run.ground_truth.as_ref().ok_or_else(|| anyhow!("{}: no ground truth (needs ground_truth.position)", run.name))?;
    let pos = gt.position.as_ref().ok_or_else(|| anyhow!("{}: no ground_truth.position (the along-track distance)", run.name))?;
    let ranges: &Stream = gt
        .ranges
        .as_ref()
        .or(run.ranges.as_ref())
        .ok_or_else(|| anyhow!("{}: no ranges (neither ground_truth.ranges nor ranges)", run.name))?;
    if ranges.columns.is_empty() {
        bail!("{}: the range stream has no columns", run.name);
    }
    // Along-track distance at the ground-truth times.
    let (x, y) = (pos.column(0), pos.column(1));
    let mut s_gt = Vec::with_capacity(pos.len());
    let mut t_gt = Vec::with_capacity(pos.len());
    let mut last: Option<(f64, f64)> = None;
    let mut s = 0.0;
    for ((t, x), y) in pos.t.iter().zip(&x).zip(&y) {
        if !(x.is_finite() && y.is_finite()) {
            continue;
        }
        if let Some((px, py)) = last {
            s += ((x - px).powi(2) + (y - py).powi(2)).sqrt();
        }
        last = Some((*x, *y));
        t_gt.push(*t);
        s_gt.push(s);
    }
    if t_gt.len() < 2 {
        bail!("{}: ground_truth.position has fewer than two valid samples", run.name);
    }
    // (s, r) at the valid range samples inside the ground truth's time span, s increasing.
    let r = ranges.column(0);
    let mut samples: Vec<(f64, f64)> = Vec::new();
    for (t, r) in ranges.t.iter().zip(&r) {
        if !r.is_finite() || *t < t_gt[0] || *t > t_gt[t_gt.len() - 1] {
            continue;
        }
        let s = interp(&t_gt, &s_gt, *t);
        match samples.last() {
            Some((s_prev, _)) if s <= *s_prev => {} // at rest: no new along-track position
            _ => samples.push((s, *r)),
        }
    }
    if samples.len() < 2 {
        bail!("{}: fewer than two valid depth-beam ranges while the vehicle moves", run.name);
    }
    // Resample each gap-free stretch.
    let mut segments: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut current: Vec<(f64, f64)> = vec![samples[0]];
    for w in samples.windows(2) {
        if w[1].0 - w[0].0 > MAX_GAP {
            segments.push(std::mem::take(&mut current));
        }
        current.push(w[1]);
    }
    segments.push(current);
    let mut resampled: Vec<(Vec<f64>, Vec<f64>)> = Vec::new();
    for seg in segments.iter().filter(|seg| seg.len() >= 2) {
        let (ss, rr): (Vec<f64>, Vec<f64>) = seg.iter().copied().unzip();
        let n = ((ss[ss.len() - 1] - ss[0]) / SPACING).floor() as usize + 1;
        let grid: Vec<f64> = (0..n).map(|k| ss[0] + k as f64 * SPACING).collect();
        let vals: Vec<f64> = grid.iter().map(|g| interp(&ss, &rr, *g)).collect();
        resampled.push((grid, vals));
    }
    // One linear trend over all segments.
    let (mut n, mut sx, mut sy, mut sxx, mut sxy) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (g, v) in &resampled {
        for (x, y) in g.iter().zip(v) {
            n += 1.0;
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
    }
    let denom = n * sxx - sx * sx;
    let slope = if denom > 0.0 { (n * sxy - sx * sy) / denom } else { 0.0 };
    let intercept = (sy - slope * sx) / n;
    Ok(resampled.into_iter().map(|(g, v)| g.iter().zip(v).map(|(x, y)| y - (intercept + slope * x)).collect()).collect())
}

/// Linear interpolation of (xs, ys) at x (xs increasing, x within their span).
fn interp(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    let i = xs.partition_point(|v| *v <= x).clamp(1, xs.len() - 1);
    let (x0, x1, y0, y1) = (xs[i - 1], xs[i], ys[i - 1], ys[i]);
    if x1 == x0 { y0 } else { y0 + (y1 - y0) * (x - x0) / (x1 - x0) }
}

/// Relief std and γ-ratios of detrended segments sampled every `spacing` m.
pub fn profile_stats(segments: &[Vec<f64>], spacing: f64, lags: &[f64]) -> ProfileStats {
    let points: usize = segments.iter().map(Vec::len).sum();
    let var = segments.iter().flatten().map(|z| z * z).sum::<f64>() / points.max(1) as f64;
    let gamma_ratio = lags
        .iter()
        .map(|h| {
            let k = (h / spacing).round() as usize;
            let (mut sum, mut pairs) = (0.0, 0usize);
            for seg in segments {
                for w in seg.windows(k + 1) {
                    sum += (w[k] - w[0]).powi(2);
                    pairs += 1;
                }
            }
            if pairs == 0 || var == 0.0 { f64::NAN } else { (0.5 * sum / pairs as f64 / var).sqrt() }
        })
        .collect();
    ProfileStats {
        points,
        length: segments.iter().map(|s| s.len().saturating_sub(1) as f64 * spacing).sum(),
        relief_std: var.sqrt(),
        gamma_ratio,
    }
}

/// The statistics of one run.
pub fn run_stats(run: &Run) -> anyhow::Result<ProfileStats> {
    Ok(profile_stats(&along_track_profile(run)?, SPACING, &LAGS))
}

/// Means (and extremes) of the statistics of several runs of one level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LevelStats {
    /// Runs averaged.
    pub runs: usize,
    pub relief_std: f64,
    pub gamma_ratio: Vec<f64>,
    /// Smallest and largest relief std over the runs, m.
    pub relief_std_range: (f64, f64),
}

impl LevelStats {
    /// Means over `stats` (at least one).
    pub fn mean(stats: &[ProfileStats]) -> LevelStats {
        let n = stats.len().max(1) as f64;
        let lags = stats.first().map_or(0, |s| s.gamma_ratio.len());
        LevelStats {
            runs: stats.len(),
            relief_std: stats.iter().map(|s| s.relief_std).sum::<f64>() / n,
            gamma_ratio: (0..lags).map(|j| stats.iter().map(|s| s.gamma_ratio[j]).sum::<f64>() / n).collect(),
            relief_std_range: stats.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| (a.min(s.relief_std), b.max(s.relief_std))),
        }
    }
}

/// The distortion level of a seabed label: the number after a leading `D` (`D7` → 7).
pub fn level_of_label(label: &str) -> Option<u8> {
    label.strip_prefix('D').and_then(|n| n.parse::<u8>().ok())
}

/// One recorded level: its label, level and runs' statistics.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RecordedLevel {
    pub label: String,
    pub level: u8,
    /// (run name, statistics), in file order.
    pub runs: Vec<(String, ProfileStats)>,
    pub mean: LevelStats,
}

/// Statistics of every recording in `bags` (manifest as in `sdpgd validate`), grouped by level
/// in increasing order.
pub fn recorded_levels(bags: &Path, manifest: Option<&Path>) -> anyhow::Result<Vec<RecordedLevel>> {
    let (recs, _, _) = recordings(bags, manifest)?;
    let mut levels: Vec<RecordedLevel> = Vec::new();
    for r in &recs {
        let level = level_of_label(&r.seabed).ok_or_else(|| {
            anyhow!("{}: seabed label `{}` is not `D<level>` (a distortion level 0..={MAX_DISTORTION})", r.file.display(), r.seabed)
        })?;
        if level > MAX_DISTORTION {
            bail!("{}: seabed label `{}`: level {level} is above {MAX_DISTORTION}", r.file.display(), r.seabed);
        }
        let stats = recording_stats(r)?;
        match levels.iter_mut().find(|l| l.label == r.seabed) {
            Some(l) => l.runs.push((r.name.clone(), stats)),
            None => levels.push(RecordedLevel {
                label: r.seabed.clone(),
                level,
                runs: vec![(r.name.clone(), stats)],
                mean: LevelStats::mean(&[]),
            }),
        }
    }
    for l in &mut levels {
        l.mean = LevelStats::mean(&l.runs.iter().map(|(_, s)| s.clone()).collect::<Vec<_>>());
    }
    levels.sort_by_key(|l| l.level);
    Ok(levels)
}

fn recording_stats(r: &Recording) -> anyhow::Result<ProfileStats> {
    let run = import_recording(r)?;
    run_stats(&run).with_context(|| format!("{}: along-track statistics", r.file.display()))
}

/// The simulated run of `sdpgd simulate --mission straight --distortion D --noise 0 --seed s`
/// over the seabed `base` (its `distortion` and `seed` replaced by D and s).
pub fn simulated_run(base: &SeabedParams, distortion: u8, seed: u64) -> anyhow::Result<Run> {
    let cfg = SimConfig {
        seed,
        seabed: SeabedParams { distortion, seed: seed as u32, ..base.clone() },
        sensors: SensorParams { range_std: 0.0, ..Default::default() },
        ..Default::default()
    };
    Ok(simulate(&cfg).map_err(|e| anyhow!("simulating distortion {distortion}, seed {seed}: {e}"))?.run)
}

/// Statistics of the simulated level `distortion` over the seeds `1..=seeds`.
pub fn simulated_level(base: &SeabedParams, distortion: u8, seeds: u64) -> anyhow::Result<LevelStats> {
    if seeds == 0 {
        bail!("seeds: must be at least 1");
    }
    let stats = (1..=seeds).map(|s| run_stats(&simulated_run(base, distortion, s)?)).collect::<anyhow::Result<Vec<_>>>()?;
    Ok(LevelStats::mean(&stats))
}

/// How a simulated level compares with a recorded one.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Comparison {
    pub label: String,
    pub level: u8,
    pub recorded: LevelStats,
    pub simulated: LevelStats,
    /// Reasons it is out of tolerance (empty: within).
    pub failures: Vec<String>,
}

/// Compare `simulated` with `recorded` against [`STD_TOLERANCE`] and [`GAMMA_TOLERANCE`].
pub fn check(label: &str, level: u8, recorded: &LevelStats, simulated: &LevelStats) -> Comparison {
    let mut failures = Vec::new();
    let rel = simulated.relief_std / recorded.relief_std - 1.0;
    if !(rel.abs() <= STD_TOLERANCE) {
        failures.push(format!(
            "relief std {:.3} m vs recorded {:.3} m ({:+.0} %, tolerance ±{:.0} %)",
            simulated.relief_std,
            recorded.relief_std,
            100.0 * rel,
            100.0 * STD_TOLERANCE
        ));
    }
    for (j, h) in LAGS.iter().enumerate() {
        let d = simulated.gamma_ratio[j] - recorded.gamma_ratio[j];
        if !(d.abs() <= GAMMA_TOLERANCE) {
            failures.push(format!(
                "γ-ratio at {h} m {:.2} vs recorded {:.2} ({d:+.2}, tolerance ±{GAMMA_TOLERANCE})",
                simulated.gamma_ratio[j], recorded.gamma_ratio[j]
            ));
        }
    }
    Comparison { label: label.into(), level, recorded: recorded.clone(), simulated: simulated.clone(), failures }
}

/// Every recorded level of `bags` against the simulator (seeds `1..=seeds`).
pub fn compare_with_recordings(
    bags: &Path,
    manifest: Option<&Path>,
    base: &SeabedParams,
    seeds: u64,
) -> anyhow::Result<(Vec<RecordedLevel>, Vec<Comparison>)> {
    let recorded = recorded_levels(bags, manifest)?;
    let mut out = Vec::new();
    for l in &recorded {
        let sim = simulated_level(base, l.level, seeds)?;
        out.push(check(&l.label, l.level, &l.mean, &sim));
    }
    Ok((recorded, out))
}

/// The comparison as a Markdown table (the issue's), with the verdict per level.
pub fn table_markdown(rows: &[Comparison]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| level | recorded runs | recorded relief std | recorded γ-ratio at 0.5 m / 2 m | simulated seeds | simulated relief std (min–max) | simulated γ-ratio at 0.5 m / 2 m | within tolerance |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---|");
    for c in rows {
        let (r, m) = (&c.recorded, &c.simulated);
        let _ = writeln!(
            s,
            "| {} | {} | {:.2} m | {:.2} / {:.2} | {} | {:.2} m ({:.2}–{:.2}) | {:.2} / {:.2} | {} |",
            c.label,
            r.runs,
            r.relief_std,
            r.gamma_ratio[0],
            r.gamma_ratio[1],
            m.runs,
            m.relief_std,
            m.relief_std_range.0,
            m.relief_std_range.1,
            m.gamma_ratio[0],
            m.gamma_ratio[1],
            if c.failures.is_empty() { "yes".to_string() } else { format!("**no**: {}", c.failures.join("; ")) }
        );
    }
    s
}

/// Per-run statistics of the recordings as a Markdown table.
pub fn recorded_runs_markdown(levels: &[RecordedLevel]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "| level | run | length (m) | relief std | γ-ratio at 0.5 m / 2 m |");
    let _ = writeln!(s, "|---|---|---:|---:|---:|");
    for l in levels {
        for (name, st) in &l.runs {
            let _ = writeln!(s, "| {} | {} | {:.1} | {:.2} m | {:.2} / {:.2} |", l.label, name, st.length, st.relief_std, st.gamma_ratio[0], st.gamma_ratio[1]);
        }
    }
    s
}

/// Simulated statistics at every level 0..=[`MAX_DISTORTION`] as a Markdown table (the levels
/// between and beyond the recorded ones).
pub fn all_levels_markdown(base: &SeabedParams, seeds: u64) -> anyhow::Result<String> {
    let mut s = String::new();
    let _ = writeln!(s, "| level | relief std (min–max over seeds) | γ-ratio at 0.5 m / 2 m |");
    let _ = writeln!(s, "|---|---:|---:|");
    for d in 0..=MAX_DISTORTION {
        let m = simulated_level(base, d, seeds)?;
        let _ = writeln!(
            s,
            "| D{d} | {:.2} m ({:.2}–{:.2}) | {:.2} / {:.2} |",
            m.relief_std, m.relief_std_range.0, m.relief_std_range.1, m.gamma_ratio[0], m.gamma_ratio[1]
        );
    }
    Ok(s)
}

/// The `seabeds` section of `docs/validation.md`.
pub fn report_markdown(command: &str, bags: &Path, base: &SeabedParams, seeds: u64, recorded: &[RecordedLevel], rows: &[Comparison]) -> String {
    let p = base;
    let mut s = String::new();
    let _ = writeln!(s, "## Seabeds: simulated against recorded (`sdpgd seabed-stats`)\n");
    let _ = writeln!(s, "Generated by\n\n```text\n{command}\n```\n");
    let _ = writeln!(
        s,
        "**Statistics.** Along-track statistics of the noise-free depth-beam range (`ranges` column 0, the thesis' \
         `dvl_sonar0`) against the distance travelled (ground-truth position), resampled every {SPACING} m, one linear \
         trend removed: the relief std σ_z and the γ-ratio sqrt(γ(h)/σ_z²) at h = 0.5 m and 2 m (0: no change over h, \
         1: uncorrelated). Recorded: every recording in `{}`, grouped by the manifest's `seabed` label, read with the \
         service's importer as `sdpgd validate` reads them; means over a level's runs. Simulated: \
         `sdpgd simulate --mission straight --distortion D --noise 0 --seed s` for s = 1..={seeds} (each seed its own \
         seabed); means, and the range of σ_z over the seeds. Tolerance: σ_z within ±{:.0} %, each γ-ratio within \
         ±{GAMMA_TOLERANCE} (the test `client/tests/sim.rs::simulated_seabeds_match_the_recorded_levels` keeps it).\n",
        bags.display(),
        100.0 * STD_TOLERANCE
    );
    s.push_str(&table_markdown(rows));
    let _ = writeln!(
        s,
        "\n**Generator.** The thesis' Blender construction (`client/src/sim/seabed.rs`): fractal Perlin noise \
         (scale {}, detail {}, roughness {}) on a plane at texture z = 0, its coordinates warped by D·{} texture units \
         of Perlin noise in all three axes, displaced by a relief amplitude of {} m at every level. Nothing is \
         tabulated per level: the levels differ only in D in that formula. The relief amplitude is the one number \
         calibrated on these recordings; scale, detail and roughness are the thesis', the warp per level Blender's.\n",
        p.scale, p.detail, p.roughness, p.warp_per_level, p.relief
    );
    let _ = writeln!(
        s,
        "**What changed (issue 17) and why.** Before, the relief amplitude grew with the level (0.15 m per level, so D0 \
         was flat) and a 4-octave warp decorrelated the relief within half a metre at every level (γ-ratio at 0.5 m \
         0.73–0.97): sub-sample \"white\" relief of a few decimetres, unlike the recorded seabeds, whose relief is \
         0.5–1 m at every level and whose correlation length falls with the level. The simulated accuracy grid and \
         the demo now run over seabeds with the recorded amplitude and semivariogram shape, so their numbers speak \
         to the regime of the recordings.\n"
    );
    let _ = writeln!(s, "Per recording:\n");
    s.push_str(&recorded_runs_markdown(recorded));
    match all_levels_markdown(base, seeds) {
        Ok(t) => {
            let _ = writeln!(s, "\nThe simulator at every level (seeds 1..={seeds}), including those without recordings:\n");
            s.push_str(&t);
        }
        Err(e) => {
            let _ = writeln!(s, "\nThe simulator at every level: failed: {e:#}");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn white_noise_has_gamma_ratio_one_and_a_line_has_no_relief() {
        // A deterministic "white" sequence: γ(h) = variance for every h ≥ one step.
        let mut x = 0x1234_5678u64;
        let z: Vec<f64> = (0..20_000)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5
            })
            .collect();
        let st = profile_stats(&[z], SPACING, &LAGS);
        assert!((st.relief_std - (1.0f64 / 12.0).sqrt()).abs() < 0.01, "{st:?}");
        for g in &st.gamma_ratio {
            assert!((g - 1.0).abs() < 0.03, "{st:?}");
        }
    }

    #[test]
    fn sine_has_the_analytic_semivariogram() {
        // z = a sin(2π s / λ): σ² = a²/2, γ(h) = a²/2 · (1 − cos(2π h / λ)) → ratio sqrt(1 − cos).
        let (a, lambda) = (0.7, 8.0);
        let z: Vec<f64> = (0..16_000).map(|k| a * (std::f64::consts::TAU * k as f64 * SPACING / lambda).sin()).collect();
        let st = profile_stats(&[z], SPACING, &LAGS);
        assert!((st.relief_std - a / 2f64.sqrt()).abs() < 1e-3, "{st:?}");
        for (g, h) in st.gamma_ratio.iter().zip(LAGS) {
            let want = (1.0 - (std::f64::consts::TAU * h / lambda).cos()).sqrt();
            assert!((g - want).abs() < 2e-3, "lag {h}: {g} vs {want}");
        }
    }

    #[test]
    fn labels_give_levels() {
        assert_eq!(level_of_label("D7"), Some(7));
        assert_eq!(level_of_label("D10"), Some(10));
        assert_eq!(level_of_label("seabed-a"), None);
    }

    #[test]
    fn tolerances_are_applied_as_stated() {
        let rec = LevelStats { runs: 2, relief_std: 1.0, gamma_ratio: vec![0.3, 0.8], relief_std_range: (0.9, 1.1) };
        let ok = LevelStats { runs: 4, relief_std: 1.24, gamma_ratio: vec![0.44, 0.66], relief_std_range: (1.0, 1.4) };
        assert!(check("D4", 4, &rec, &ok).failures.is_empty());
        let bad = LevelStats { relief_std: 0.74, gamma_ratio: vec![0.46, 0.8], ..ok };
        assert_eq!(check("D4", 4, &rec, &bad).failures.len(), 2);
    }
}
