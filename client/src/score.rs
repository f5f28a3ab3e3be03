//! Scoring a job's results against the simulator's ground truth (not against the noisy
//! measurements, as the thesis did): RMSE of x, y (m) and of the depth row in range units (m),
//! and R² (squared Pearson correlation, `estimator::metrics`) of the depth row.
//!
//! The truth at the problem's sample times (`times` in the results) is linearly interpolated
//! from the run's ground-truth streams: position (`ground_truth.position`) and the noise-free
//! range of the depth beam (`ground_truth.ranges`, column `range_beam`). The SDP-GD depth row is
//! turned back into a range with the results' `depth_offset`; the sonar-SLAM baseline's
//! `ranges` are ranges already, and the `smoothing-spline` process's `predicted` is in the
//! SDP-GD rows' units. The diagnostic row [`ORACLE`] is the same smoothing spline of the raw
//! range with its λ chosen against the truth (`estimator::baselines::smoothing_spline::oracle`):
//! the best any smoothing spline could do, it **uses the truth** and is never ranked.
//! [`target_table`] states the accuracy targets of issue 16 per seabed.

use std::fmt::Write as _;

use anyhow::{Context, anyhow, bail};
use estimator::baselines::smoothing_spline;
use estimator::metrics;
use sdpgd_server::runs::{Run, Stream};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// The `smoothing-spline` process (λ by the marginal likelihood, no truth), as scored.
pub const SPLINE: &str = "smoothing-spline";
/// The smoothing spline of the raw range with λ chosen against the truth: a diagnostic that
/// uses the truth, never ranked.
pub const ORACLE: &str = "oracle smoother (uses the truth)";
/// The raw (noisy) range at the sample times.
pub const RAW: &str = "raw measurement";
/// SDP-GD's output map on the nominal state (the thesis' reconstruction).
pub const SDPGD_PREDICTED: &str = "sdpgd (C_k x̄_k)";
/// SDP-GD's output map on the smoothed state (what the service grids as its map).
pub const SDPGD_SMOOTHED: &str = "sdpgd (smoothed)";

/// Linear interpolation of stream column `j` at `t`; NaN outside the stream, or when either
/// neighbour is missing.
pub fn interpolate(s: &Stream, j: usize, t: f64) -> f64 {
    let ts = &s.t;
    if ts.is_empty() || !(t >= ts[0] && t <= *ts.last().unwrap()) {
        return f64::NAN;
    }
    let i = ts.partition_point(|x| *x <= t);
    if i == 0 {
        return s.values[0][j].unwrap_or(f64::NAN);
    }
    if ts[i - 1] == t || i >= ts.len() {
        return s.values[i - 1][j].unwrap_or(f64::NAN);
    }
    let (a, b) = (s.values[i - 1][j], s.values[i][j]);
    match (a, b) {
        (Some(a), Some(b)) => {
            let w = (t - ts[i - 1]) / (ts[i] - ts[i - 1]);
            a + w * (b - a)
        }
        _ => f64::NAN,
    }
}

/// Scores of one method.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MethodScores {
    pub method: String,
    pub rmse_x: Option<f64>,
    pub rmse_y: Option<f64>,
    pub rmse_depth: Option<f64>,
    pub r2_depth: Option<f64>,
    /// Valid depth pairs scored.
    pub n_depth: usize,
}

/// Profiles along the track at the sample times, for plots and scores (NaN = missing).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Profiles {
    pub times: Vec<f64>,
    pub true_x: Vec<f64>,
    pub true_y: Vec<f64>,
    pub true_range: Vec<f64>,
    /// The recorded (noisy) range, interpolated like the truth (so σ = 0 scores 0).
    pub measured_range: Vec<f64>,
    /// (method name, x, y, range) per method.
    pub methods: Vec<(String, Vec<f64>, Vec<f64>, Vec<f64>)>,
}

fn matrix(v: &Value, field: &str) -> anyhow::Result<Vec<Vec<f64>>> {
    let rows = v.as_array().ok_or_else(|| anyhow!("results.{field} is not an array"))?;
    Ok(rows
        .iter()
        .map(|r| match r {
            Value::Array(c) => c.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect(),
            x => vec![x.as_f64().unwrap_or(f64::NAN)],
        })
        .collect())
}

fn score(method: &str, p: &Profiles, x: &[f64], y: &[f64], r: &[f64]) -> MethodScores {
    let ok = |v: Result<f64, metrics::MetricError>| v.ok();
    let depth = metrics::scores(r, &p.true_range).ok();
    MethodScores {
        method: method.into(),
        rmse_x: ok(metrics::rmse(x, &p.true_x)),
        rmse_y: ok(metrics::rmse(y, &p.true_y)),
        rmse_depth: depth.and_then(|s| s.rmse),
        r2_depth: depth.and_then(|s| s.r2),
        n_depth: depth.map(|s| s.n).unwrap_or(0),
    }
}

/// Score the results of an `sdpgd` job on `run` (with the `compare` results of the sonar-SLAM
/// baselines, named by their process ids, if any), plus the raw measurement as a reference row.
/// `range_beam` is the problem's depth beam.
pub fn score_results(run: &Run, results: &Value, range_beam: usize) -> anyhow::Result<(Vec<MethodScores>, Profiles)> {
    let gt = run.ground_truth.as_ref().ok_or_else(|| anyhow!("the run has no ground truth to score against"))?;
    let pos = gt.position.as_ref().ok_or_else(|| anyhow!("the run has no ground-truth position"))?;
    let rng = gt.ranges.as_ref().ok_or_else(|| anyhow!("the run has no ground-truth ranges"))?;
    let times: Vec<f64> = serde_json::from_value(results.get("times").cloned().unwrap_or(Value::Null))
        .context("results.times (a job on a run has the sample times)")?;
    let rows: Vec<String> = serde_json::from_value(results.get("row_names").cloned().unwrap_or(Value::Null)).context("results.row_names")?;
    let offset = results.get("depth_offset").and_then(|v| v.as_f64());
    let mut p = Profiles {
        true_x: times.iter().map(|t| interpolate(pos, 0, *t)).collect(),
        true_y: times.iter().map(|t| interpolate(pos, 1, *t)).collect(),
        true_range: times.iter().map(|t| interpolate(rng, range_beam, *t)).collect(),
        measured_range: run.ranges.as_ref().map(|s| times.iter().map(|t| interpolate(s, range_beam, *t)).collect()).unwrap_or_default(),
        times: times.clone(),
        methods: vec![],
    };
    let n = times.len();
    let nan = vec![f64::NAN; n];
    let col = |m: &[Vec<f64>], name: &str| -> Vec<f64> {
        match rows.iter().position(|r| r == name) {
            Some(i) => m.iter().map(|r| r.get(i).copied().unwrap_or(f64::NAN)).collect(),
            None => vec![f64::NAN; m.len()],
        }
    };
    let mut out = Vec::new();
    let spline = results.get("compare").and_then(|c| c.get(SPLINE)).and_then(|s| s.get("predicted"));
    for (label, key, v) in [
        (SDPGD_PREDICTED, "predicted", results.get("predicted")),
        (SDPGD_SMOOTHED, "smoothed", results.get("smoothed")),
        (SPLINE, "compare.smoothing-spline.predicted", spline),
    ] {
        let Some(v) = v.filter(|v| !v.is_null()) else { continue };
        let m = matrix(v, key)?;
        if m.len() != n {
            bail!("results.{key} has {} rows, results.times {n}", m.len());
        }
        let x = col(&m, "x");
        let y = col(&m, "y");
        let r: Vec<f64> = match offset {
            Some(o) => col(&m, "depth").iter().map(|d| d + o).collect(),
            None => nan.clone(),
        };
        out.push(score(label, &p, &x, &y, &r));
        p.methods.push((label.into(), x, y, r));
    }
    // The sonar-SLAM baselines (`sonar-slam`, `sonar-slam-prefiltered`), raw map first.
    if let Some(compare) = results.get("compare").and_then(|c| c.as_object()) {
        let mut keys: Vec<&String> = compare.keys().filter(|k| k.starts_with("sonar-slam")).collect();
        keys.sort_by_key(|k| (k.len(), k.to_string()));
        for key in keys {
            let ss = &compare[key.as_str()];
            let m = matrix(ss.get("positions").unwrap_or(&Value::Null), &format!("compare.{key}.positions"))?;
            let r: Vec<f64> = ss.get("ranges").and_then(|v| v.as_array()).map(|a| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect()).unwrap_or_default();
            if m.len() != n || r.len() != n {
                bail!("compare.{key} has {} positions and {} ranges for {n} sample times", m.len(), r.len());
            }
            let x: Vec<f64> = m.iter().map(|r| r.first().copied().unwrap_or(f64::NAN)).collect();
            let y: Vec<f64> = m.iter().map(|r| r.get(1).copied().unwrap_or(f64::NAN)).collect();
            out.push(score(key, &p, &x, &y, &r));
            p.methods.push((key.to_string(), x, y, r));
        }
    }
    // The oracle: the spline of the raw range with λ against the truth (depth only).
    if let Some(r) = oracle_range(&p) {
        out.push(score(ORACLE, &p, &nan, &nan, &r));
        p.methods.push((ORACLE.into(), nan.clone(), nan.clone(), r));
    }
    let meas = p.measured_range.clone();
    out.push(score(RAW, &p, &nan, &nan, &meas));
    Ok((out, p))
}

/// The oracle smoother's range at the sample times: the smoothing spline of the raw range
/// whose λ minimises the RMSE against the true range. `None` when there are too few valid
/// samples or the times are not increasing.
fn oracle_range(p: &Profiles) -> Option<Vec<f64>> {
    if p.measured_range.len() != p.times.len() {
        return None;
    }
    smoothing_spline::oracle(&p.times, &p.measured_range, &p.true_range).ok().map(|f| f.smoothed)
}

/// Whether a method row is a diagnostic or reference that is never ranked (the raw
/// measurement, the oracle).
pub fn is_unranked(method: &str) -> bool {
    method == RAW || method == ORACLE
}

/// One seabed's mean depth RMSE per (σ, method), for [`target_table`].
pub type DepthLookup<'a> = dyn Fn(&str, f64, &str) -> Option<f64> + 'a;

/// The accuracy targets of issue 16 per seabed, as a Markdown table (met / not met, with the
/// worst ratio where not met). SDP-GD is `sdpgd (smoothed)`, the reconstruction the service
/// grids as its map (C_k x̄_k where a case has no smoothed row). `depth(seabed, σ, method)` is
/// the mean depth RMSE over the seabed's cases. Targets:
/// σ = 0: ≤ 0.005 m; σ = 0.01: ≤ 1.1 × raw; σ ≥ 0.1: ≤ 1.1 × the oracle and ≤ 1.05 × raw;
/// every σ > 0: below every sonar-SLAM baseline and ≤ 1.02 × `smoothing-spline`.
/// A target with no σ to judge is `—`.
pub fn target_table(seabeds: &[String], noises: &[f64], sonar: &[String], depth: &DepthLookup) -> String {
    /// What SDP-GD is held to at one σ.
    enum Bound {
        /// At most this many metres.
        Metres(f64),
        /// At most this factor times a method's RMSE.
        Times(f64, &'static str),
        /// Strictly below every sonar-SLAM baseline.
        BelowSonar,
    }
    let targets: [(&str, fn(f64) -> bool, Bound); 6] = [
        ("σ = 0: ≤ 0.005 m", |n| n == 0.0, Bound::Metres(0.005)),
        ("σ = 0.01: ≤ 1.1 × raw", |n| (n - 0.01).abs() < 1e-12, Bound::Times(1.1, RAW)),
        ("σ ≥ 0.1: ≤ 1.1 × oracle", |n| n >= 0.1 - 1e-12, Bound::Times(1.1, ORACLE)),
        ("σ ≥ 0.1: ≤ 1.05 × raw", |n| n >= 0.1 - 1e-12, Bound::Times(1.05, RAW)),
        ("σ > 0: below both sonar-SLAM", |n| n > 0.0, Bound::BelowSonar),
        ("σ > 0: ≤ 1.02 × smoothing-spline", |n| n > 0.0, Bound::Times(1.02, SPLINE)),
    ];
    let sdpgd = |s: &str, n: f64| depth(s, n, SDPGD_SMOOTHED).or_else(|| depth(s, n, SDPGD_PREDICTED));
    // (bound value, what it is, strict) at (seabed, σ).
    let bounds = |b: &Bound, s: &str, n: f64| -> Vec<(f64, String, bool)> {
        match b {
            Bound::Metres(m) => vec![(*m, format!("{m} m"), false)],
            Bound::Times(f, m) => depth(s, n, m).map(|v| vec![(f * v, format!("{f} × {m}"), false)]).unwrap_or_default(),
            Bound::BelowSonar => sonar.iter().filter_map(|b| depth(s, n, b).map(|v| (v, b.clone(), true))).collect(),
        }
    };
    let mut out = String::from("| seabed |");
    for t in &targets {
        let _ = write!(out, " {} |", t.0);
    }
    out.push_str("\n|---|");
    for _ in &targets {
        out.push_str("---|");
    }
    out.push('\n');
    let mut met = [(0usize, 0usize); 6];
    for s in seabeds {
        let _ = write!(out, "| {s} |");
        for (ti, (_, applies, bound)) in targets.iter().enumerate() {
            let mut judged = false;
            let mut misses: Vec<(f64, String)> = Vec::new();
            for &n in noises.iter().filter(|n| applies(**n)) {
                let Some(v) = sdpgd(s, n) else { continue };
                for (b, what, strict) in bounds(bound, s, n) {
                    judged = true;
                    if !(if strict { v < b } else { v <= b }) {
                        misses.push((v / b, format!("σ={n}: {v:.4} vs {what} {b:.4}")));
                    }
                }
            }
            let cell = if !judged {
                "—".to_string()
            } else if misses.is_empty() {
                met[ti] = (met[ti].0 + 1, met[ti].1 + 1);
                "met".to_string()
            } else {
                met[ti].1 += 1;
                misses.sort_by(|a, b| b.0.total_cmp(&a.0));
                format!("**not met** ({} σ; worst {:.2}×: {})", misses.len(), misses[0].0, misses[0].1)
            };
            let _ = write!(out, " {cell} |");
        }
        out.push('\n');
    }
    out.push_str("| **met on** |");
    for (m, n) in met {
        let _ = write!(out, " {m} of {n} |");
    }
    out.push('\n');
    out
}

/// The accuracy table as text (the shape of the thesis' Tables 7-1 to 7-4).
pub fn table(scores: &[MethodScores]) -> String {
    let f = |v: Option<f64>| v.map(|x| format!("{x:>10.4}")).unwrap_or_else(|| format!("{:>10}", "—"));
    let mut s = format!("{:<20} {:>10} {:>10} {:>10} {:>10}\n", "method", "RMSE x", "RMSE y", "RMSE depth", "R² depth");
    for m in scores {
        s.push_str(&format!("{:<20} {} {} {} {}\n", m.method, f(m.rmse_x), f(m.rmse_y), f(m.rmse_depth), f(m.r2_depth)));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_target_table_says_met_or_not_per_seabed() {
        let noises = [0.0, 0.01, 0.1, 1.0];
        let sonar = vec!["sonar-slam".to_string(), "sonar-slam-prefiltered".to_string()];
        // Seabed A meets every target; B misses σ = 0 (0.02 m), is above the raw-map baseline at
        // σ = 0.1 and 3 % above the spline at σ = 1.
        let lookup = |s: &str, n: f64, m: &str| -> Option<f64> {
            let sd = match (s, n) {
                (_, 0.0) => if s == "A" { 0.004 } else { 0.02 },
                (_, n) if n == 0.01 => 0.0105,
                ("B", n) if n == 0.1 => 0.0950,
                ("B", _) => 0.515,
                (_, n) if n == 0.1 => 0.090,
                _ => 0.45,
            };
            Some(match m {
                SDPGD_SMOOTHED => sd,
                RAW => n,
                ORACLE => 0.9 * n,
                SPLINE => if s == "B" && n == 1.0 { 0.5 } else { 1.05 * n },
                "sonar-slam" => if s == "B" && n == 0.1 { 0.094 } else { 1.2 * n },
                "sonar-slam-prefiltered" => 1.3 * n,
                _ => return None,
            })
        };
        let t = target_table(&["A".into(), "B".into()], &noises, &sonar, &lookup);
        let lines: Vec<&str> = t.lines().collect();
        assert_eq!(lines.len(), 2 + 2 + 1, "{t}");
        assert_eq!(lines[2], "| A | met | met | met | met | met | met |", "{t}");
        let b: Vec<&str> = lines[3].split('|').map(str::trim).collect();
        assert!(b[2].starts_with("**not met** (1 σ; worst 4.00×"), "{t}");
        assert_eq!(b[3], "met");
        assert!(b[6].starts_with("**not met** (1 σ;") && b[6].contains("sonar-slam 0.0940"), "{t}");
        assert!(b[7].starts_with("**not met** (1 σ; worst 1.01×") && b[7].contains("σ=1"), "{t}");
        assert_eq!(lines[4], "| **met on** | 1 of 2 | 2 of 2 | 2 of 2 | 2 of 2 | 1 of 2 | 1 of 2 |", "{t}");
        // Without the σ a target needs: `—`, not counted.
        let t0 = target_table(&["A".into()], &[0.5], &sonar, &lookup);
        assert!(t0.lines().nth(2).unwrap().starts_with("| A | — | — | met |"), "{t0}");
        assert!(t0.contains("| 0 of 0 | 0 of 0 | 1 of 1 |"), "{t0}");
    }

    #[test]
    fn interpolation_is_linear_and_respects_gaps() {
        let s = Stream { columns: vec!["a".into()], t: vec![0.0, 1.0, 2.0, 3.0], values: vec![vec![Some(0.0)], vec![Some(2.0)], vec![None], vec![Some(6.0)]] };
        assert_eq!(interpolate(&s, 0, 0.25), 0.5);
        assert_eq!(interpolate(&s, 0, 1.0), 2.0);
        assert!(interpolate(&s, 0, 1.5).is_nan());
        assert!(interpolate(&s, 0, -0.1).is_nan());
        assert!(interpolate(&s, 0, 3.1).is_nan());
        assert_eq!(interpolate(&s, 0, 3.0), 6.0);
    }
}
