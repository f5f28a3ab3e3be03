//! Scoring a job's results against the simulator's ground truth (not against the noisy
//! measurements, as the thesis did): RMSE of x, y (m) and of the depth row in range units (m),
//! and R² (squared Pearson correlation, `estimator::metrics`) of the depth row.
//!
//! The truth at the problem's sample times (`times` in the results) is linearly interpolated
//! from the run's ground-truth streams: position (`ground_truth.position`) and the noise-free
//! range of the depth beam (`ground_truth.ranges`, column `range_beam`). The SDP-GD depth row is
//! turned back into a range with the results' `depth_offset`; the sonar-SLAM baseline's
//! `ranges` are ranges already.

use anyhow::{Context, anyhow, bail};
use estimator::metrics;
use sdpgd_server::runs::{Run, Stream};
use serde::{Deserialize, Serialize};
use serde_json::Value;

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
    for (label, key) in [("sdpgd (C_k x̄_k)", "predicted"), ("sdpgd (smoothed)", "smoothed")] {
        let Some(v) = results.get(key).filter(|v| !v.is_null()) else { continue };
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
    let meas = p.measured_range.clone();
    out.push(score("raw measurement", &p, &nan, &nan, &meas));
    Ok((out, p))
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
