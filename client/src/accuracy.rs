//! `sdpgd accuracy`: the thesis' accuracy grid through a server.
//!
//! For each distortion × noise σ × input variant, two straight passes over one seabed are
//! simulated (map from the first, test on the second), an `sdpgd` job with the sonar-SLAM
//! baseline is run on the test pass, and both are scored against the simulator's ground truth.
//! Jobs are all submitted first (the server queues them), then followed in order. Writes
//! `accuracy.csv`, `tables.txt` (one table per input variant, the shape of the thesis' Tables
//! 7-1 to 7-4), `rmse_vs_noise_<input>.png` and one `profile_<case>.png` per case.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use sdpgd_server::runs::InputKind;
use serde::{Deserialize, Serialize};

use crate::api::{Api, Protocol};
use crate::jobs::{self, JobSpec};
use crate::plot;
use crate::score::{self, MethodScores};
use crate::sim::seabed::SeabedParams;
use crate::sim::sensors::SensorParams;
use crate::sim::{SimConfig, simulate};

/// The thesis' distortion levels.
pub const THESIS_DISTORTIONS: [u8; 10] = [0, 1, 2, 3, 4, 6, 7, 8, 10, 12];
/// The thesis' noise levels σ, m.
pub const THESIS_NOISES: [f64; 5] = [0.0, 0.01, 0.1, 0.5, 1.0];

/// Options.
#[derive(Clone, Debug)]
pub struct AccuracyOptions {
    pub server: String,
    pub protocol: Protocol,
    pub distortions: Vec<u8>,
    pub noises: Vec<f64>,
    /// `"reference"` and/or `"control"`.
    pub inputs: Vec<String>,
    /// Pass length, s.
    pub duration: f64,
    pub seed: u64,
    pub rate_hz: f64,
    pub out: PathBuf,
    pub quiet: bool,
}

/// One scored case.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CaseResult {
    pub distortion: u8,
    pub noise: f64,
    pub input: String,
    pub snr_db: Option<f64>,
    pub job: String,
    pub scores: Vec<MethodScores>,
    /// Set when the case failed.
    pub error: Option<String>,
}

/// Run the grid.
pub async fn run_accuracy(o: &AccuracyOptions) -> anyhow::Result<Vec<CaseResult>> {
    if o.distortions.is_empty() || o.noises.is_empty() || o.inputs.is_empty() {
        anyhow::bail!("distortions, noises and inputs must each name at least one level");
    }
    if let Some(i) = o.inputs.iter().find(|i| *i != "reference" && *i != "control") {
        anyhow::bail!("inputs: `{i}` is neither `reference` nor `control`");
    }
    if o.distortions.len() * o.noises.len() * o.inputs.len() > 1000 {
        anyhow::bail!("the grid has more than 1000 cases");
    }
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let mut api = Api::connect(&o.server, o.protocol).await?;
    // Submit every case.
    let mut pending = Vec::new();
    for input in &o.inputs {
        for &d in &o.distortions {
            for &sigma in &o.noises {
                let base = SimConfig {
                    duration: o.duration,
                    input_kind: if input == "control" { InputKind::ThrusterCommand } else { InputKind::VelocityCommand },
                    seabed: SeabedParams { distortion: d, seed: o.seed as u32 + d as u32, ..Default::default() },
                    sensors: SensorParams { range_std: sigma, ..Default::default() },
                    ..Default::default()
                };
                let map = simulate(&SimConfig { seed: o.seed, name: Some(format!("acc-map-D{d}-s{sigma}-{input}")), ..base.clone() })?;
                let test = simulate(&SimConfig { seed: o.seed + 1, name: Some(format!("acc-test-D{d}-s{sigma}-{input}")), ..base })?;
                let map_id = jobs::upload(&mut api, &map.run).await?;
                let test_id = jobs::upload(&mut api, &test.run).await?;
                let spec = JobSpec { input: input.clone(), rate_hz: o.rate_hz, compare: vec!["sonar-slam".into()], ..Default::default() };
                let job = jobs::submit(&mut api, "sdpgd", &jobs::execute_body(&test_id, Some(&map_id), &spec)).await?;
                pending.push((d, sigma, input.clone(), test, job));
            }
        }
    }
    let total = pending.len();
    let mut out = Vec::new();
    for (i, (d, sigma, input, test, job)) in pending.into_iter().enumerate() {
        if !o.quiet {
            eprintln!("[{}/{total}] distortion {d}, σ = {sigma} m, {input} input: job {job}", i + 1);
        }
        let scored = async {
            jobs::follow(&mut api, &job, o.quiet).await?;
            let results = api.results(&job).await?;
            score::score_results(&test.run, &results, 0)
        }
        .await;
        let case = match scored {
            Ok((scores, profiles)) => {
                let p = o.out.join(format!("profile_D{d}_s{sigma}_{input}.png"));
                if let Err(e) = plot::profile_png(&p, &profiles, &format!("distortion {d}, σ = {sigma} m, {input} input")) {
                    eprintln!("plot {}: {e}", p.display());
                }
                CaseResult { distortion: d, noise: sigma, input, snr_db: test.report.snr_db, job, scores, error: None }
            }
            Err(e) => CaseResult { distortion: d, noise: sigma, input, snr_db: test.report.snr_db, job, scores: vec![], error: Some(format!("{e:#}")) },
        };
        out.push(case);
    }
    write_outputs(o, &out)?;
    Ok(out)
}

fn cell(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.4}")).unwrap_or_default()
}

/// The tables (one per input variant) as text.
pub fn tables(cases: &[CaseResult]) -> String {
    let mut s = String::new();
    let mut inputs: Vec<&str> = cases.iter().map(|c| c.input.as_str()).collect();
    inputs.dedup();
    for input in inputs {
        let _ = writeln!(s, "\n{input} input — RMSE x, y, depth (m) and R² depth, scored against ground truth");
        let _ = writeln!(s, "{:>4} {:>6} {:<18} {:>9} {:>9} {:>9} {:>9}", "D", "σ", "method", "RMSE x", "RMSE y", "RMSE z", "R² z");
        for c in cases.iter().filter(|c| c.input == input) {
            if let Some(e) = &c.error {
                let _ = writeln!(s, "{:>4} {:>6} failed: {e}", c.distortion, c.noise);
                continue;
            }
            for m in &c.scores {
                let f = |v: Option<f64>| v.map(|x| format!("{x:>9.4}")).unwrap_or_else(|| format!("{:>9}", "—"));
                let _ = writeln!(s, "{:>4} {:>6} {:<18} {} {} {} {}", c.distortion, c.noise, m.method, f(m.rmse_x), f(m.rmse_y), f(m.rmse_depth), f(m.r2_depth));
            }
        }
    }
    s
}

fn write_outputs(o: &AccuracyOptions, cases: &[CaseResult]) -> anyhow::Result<()> {
    let mut csv = String::from("input,distortion,noise,snr_db,method,rmse_x,rmse_y,rmse_depth,r2_depth,n_depth,job,error\n");
    for c in cases {
        if c.scores.is_empty() {
            let _ = writeln!(csv, "{},{},{},{},,,,,,,{},\"{}\"", c.input, c.distortion, c.noise, cell(c.snr_db), c.job, c.error.clone().unwrap_or_default().replace('"', "'"));
        }
        for m in &c.scores {
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{},{},{},{},{},{},",
                c.input, c.distortion, c.noise, cell(c.snr_db), m.method, cell(m.rmse_x), cell(m.rmse_y), cell(m.rmse_depth), cell(m.r2_depth), m.n_depth, c.job
            );
        }
    }
    std::fs::write(o.out.join("accuracy.csv"), csv)?;
    std::fs::write(o.out.join("tables.txt"), tables(cases))?;
    std::fs::write(o.out.join("accuracy.json"), serde_json::to_vec_pretty(cases)?)?;
    // RMSE depth against noise, mean over distortions, per method and input.
    let mut inputs: Vec<&str> = cases.iter().map(|c| c.input.as_str()).collect();
    inputs.dedup();
    for input in inputs {
        let mut noises: Vec<f64> = cases.iter().filter(|c| c.input == input).map(|c| c.noise).collect();
        noises.sort_by(|a, b| a.partial_cmp(b).unwrap());
        noises.dedup();
        let mut methods: Vec<String> = cases.iter().flat_map(|c| c.scores.iter().map(|m| m.method.clone())).collect();
        methods.sort();
        methods.dedup();
        let mut series = Vec::new();
        for m in &methods {
            let means: Vec<f64> = noises
                .iter()
                .map(|n| {
                    let v: Vec<f64> = cases
                        .iter()
                        .filter(|c| c.input == input && c.noise == *n)
                        .flat_map(|c| c.scores.iter().filter(|s| &s.method == m).filter_map(|s| s.rmse_depth))
                        .collect();
                    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
                })
                .collect();
            series.push((m.clone(), means));
        }
        let p = o.out.join(format!("rmse_vs_noise_{input}.png"));
        if let Err(e) = plot::lines_png(&p, &noises, &series, &format!("depth RMSE vs noise, {input} input (mean over distortions)"), "range noise σ (m)", "depth RMSE vs ground truth (m)") {
            eprintln!("plot {}: {e}", p.display());
        }
    }
    Ok(())
}
