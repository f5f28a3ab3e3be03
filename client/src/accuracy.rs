//! `sdpgd accuracy`: the thesis' accuracy grid through a server.
//!
//! For each distortion × noise σ × input variant, two straight passes over one seabed are
//! simulated (map from the first, test on the second), an `sdpgd` job with the sonar-SLAM
//! baseline is run on the test pass, and both are scored against the simulator's ground truth.
//! Jobs are all submitted first (the server queues them), then followed in order. Writes
//! `accuracy.csv`, `accuracy.json`, `tables.txt` (one table per input variant), `tables.md`
//! (the shape of the thesis' Tables 7-1 to 7-4: RMSE x, RMSE y, RMSE depth, R² depth, one table
//! each, rows distortion × method, columns input × σ), `rmse_vs_noise_<input>.png`,
//! `r2_vs_noise_<input>.png` and one `profile_<case>.png` per case (reconstruction vs truth vs
//! measurement). [`report_markdown`] is the `accuracy` section of `docs/validation.md`.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use sdpgd_server::runs::{InputKind, Run};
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

/// Method labels as [`score::score_results`] names them, in table order.
pub use crate::score::{ORACLE, RAW, SDPGD_PREDICTED, SDPGD_SMOOTHED, SPLINE};
/// The sonar-SLAM baseline without the pre-filter.
pub const SONAR_SLAM: &str = "sonar-slam";
/// The sonar-SLAM baseline with the Butterworth pre-filter on the map's ranges.
pub const SONAR_SLAM_PREFILTERED: &str = "sonar-slam-prefiltered";
/// Prefix of the rows that hold published values (`--published`), e.g. `thesis: sdpgd`.
pub const PUBLISHED_PREFIX: &str = "thesis: ";

/// Published values (e.g. the thesis' Tables 7-1 to 7-4) from a CSV file with the header
/// `input,noise,distortion,method,rmse_x,rmse_y,rmse_depth,r2_depth` (empty cell = not
/// published), merged into the matching cases as rows `thesis: <method>` so that every table
/// shows them beside ours. They are never bold and not in the means (the thesis scored against
/// the noisy measurement, not the truth). Every row must match a case of the grid; errors name
/// the line and the column.
pub fn merge_published(cases: &mut [CaseResult], path: &Path) -> anyhow::Result<usize> {
    let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("--published {}: {e}", path.display()))?;
    let mut rd = csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(text.as_bytes());
    let header: Vec<String> = rd.headers().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?.iter().map(str::to_string).collect();
    const COLUMNS: [&str; 8] = ["input", "noise", "distortion", "method", "rmse_x", "rmse_y", "rmse_depth", "r2_depth"];
    if header != COLUMNS {
        anyhow::bail!("{}: line 1: the header must be `{}`, found `{}`", path.display(), COLUMNS.join(","), header.join(","));
    }
    let mut merged = 0;
    for (i, rec) in rd.records().enumerate() {
        let line = i + 2;
        let rec = rec.map_err(|e| anyhow::anyhow!("{}: line {line}: {e}", path.display()))?;
        let num = |col: usize| -> anyhow::Result<Option<f64>> {
            let v = rec.get(col).unwrap_or("");
            if v.is_empty() {
                return Ok(None);
            }
            let x: f64 = v.parse().map_err(|_| anyhow::anyhow!("{}: line {line}, column `{}`: not a number: `{v}`", path.display(), COLUMNS[col]))?;
            if !x.is_finite() {
                anyhow::bail!("{}: line {line}, column `{}`: must be finite", path.display(), COLUMNS[col]);
            }
            Ok(Some(x))
        };
        let (input, method) = (rec.get(0).unwrap_or("").to_string(), rec.get(3).unwrap_or("").to_string());
        let noise = num(1)?.ok_or_else(|| anyhow::anyhow!("{}: line {line}, column `noise`: required", path.display()))?;
        let distortion = num(2)?.ok_or_else(|| anyhow::anyhow!("{}: line {line}, column `distortion`: required", path.display()))?;
        if method.is_empty() {
            anyhow::bail!("{}: line {line}, column `method`: required", path.display());
        }
        let case = cases
            .iter_mut()
            .find(|c| c.input == input && (c.noise - noise).abs() < 1e-12 && f64::from(c.distortion) == distortion)
            .ok_or_else(|| anyhow::anyhow!("{}: line {line}: no case input {input}, σ {noise}, distortion {distortion} in this grid", path.display()))?;
        case.scores.push(MethodScores {
            method: format!("{PUBLISHED_PREFIX}{method}"),
            rmse_x: num(4)?,
            rmse_y: num(5)?,
            rmse_depth: num(6)?,
            r2_depth: num(7)?,
            n_depth: 0,
        });
        merged += 1;
    }
    Ok(merged)
}

fn is_published(method: &str) -> bool {
    method.starts_with(PUBLISHED_PREFIX)
}

/// Options.
#[derive(Clone, Debug)]
pub struct AccuracyOptions {
    pub server: String,
    pub protocol: Protocol,
    /// Bearer token the server requires (`SDPGD_AUTH_TOKEN`), if any.
    pub token: Option<String>,
    pub distortions: Vec<u8>,
    pub noises: Vec<f64>,
    /// `"reference"` and/or `"control"`.
    pub inputs: Vec<String>,
    /// Pass length, s.
    pub duration: f64,
    pub seed: u64,
    /// Uniform problem sample rate (the thesis' mode); `None`: the samples as recorded.
    pub rate_hz: Option<f64>,
    pub out: PathBuf,
    pub quiet: bool,
    /// Baseline processes compared with SDP-GD in every job (`compare`); default
    /// [`default_baselines`].
    pub baselines: Vec<String>,
}

/// The baselines this build's service offers: `sonar-slam` and, when the service has them,
/// `sonar-slam-prefiltered` (the Butterworth pre-filter on the map's ranges) and
/// `smoothing-spline` (the classical smoother of each row, no truth used).
pub fn default_baselines() -> Vec<String> {
    [SONAR_SLAM, SONAR_SLAM_PREFILTERED, SPLINE].iter().filter(|p| sdpgd_server::model::PROCESSES.contains(p)).map(|p| p.to_string()).collect()
}

impl Default for AccuracyOptions {
    /// The thesis' full grid on `http://127.0.0.1:8080` over REST, 55 s passes at 2 Hz, seed 1,
    /// into `accuracy-out`.
    fn default() -> Self {
        AccuracyOptions {
            server: "http://127.0.0.1:8080".into(),
            protocol: Protocol::Rest,
            token: None,
            distortions: THESIS_DISTORTIONS.to_vec(),
            noises: THESIS_NOISES.to_vec(),
            inputs: vec!["reference".into(), "control".into()],
            duration: 55.0,
            seed: 1,
            rate_hz: None,
            out: PathBuf::from("accuracy-out"),
            quiet: true,
            baselines: default_baselines(),
        }
    }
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
    /// The job's run time on the server (started to finished), s.
    #[serde(default)]
    pub job_seconds: Option<f64>,
    /// The problem builder's note on the noise scales it chose (`results.built.noise_note`).
    #[serde(default)]
    pub noise_note: Option<String>,
}

impl CaseResult {
    /// The scores of `method`, if the case has them.
    pub fn method(&self, method: &str) -> Option<&MethodScores> {
        self.scores.iter().find(|m| m.method == method)
    }
}

/// How long the grid took.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct GridTiming {
    /// Whole grid, s (simulation, upload, queueing, solving, scoring, plots).
    pub wall_s: f64,
    /// Simulating and uploading the passes and submitting the jobs, s.
    pub submit_s: f64,
    /// Sum of the jobs' server run times, s.
    pub jobs_s: f64,
}

fn check_options(o: &AccuracyOptions) -> anyhow::Result<()> {
    if o.distortions.is_empty() || o.noises.is_empty() || o.inputs.is_empty() {
        anyhow::bail!("distortions, noises and inputs must each name at least one level");
    }
    if let Some(i) = o.inputs.iter().find(|i| *i != "reference" && *i != "control") {
        anyhow::bail!("inputs: `{i}` is neither `reference` nor `control`");
    }
    if let Some(d) = o.distortions.iter().find(|d| **d > 12) {
        anyhow::bail!("distortions: {d} is outside 0..=12");
    }
    if let Some(n) = o.noises.iter().find(|n| !(n.is_finite() && **n >= 0.0)) {
        anyhow::bail!("noises: {n} is not a non-negative σ in m");
    }
    if !(o.duration.is_finite() && o.duration >= 5.0 && o.duration <= 3600.0) {
        anyhow::bail!("duration: {} s is outside 5..=3600 s", o.duration);
    }
    if o.rate_hz.is_some_and(|r| !(r.is_finite() && r > 0.0)) {
        anyhow::bail!("rate_hz: must be a positive rate in Hz");
    }
    if let Some(b) = o.baselines.iter().find(|b| !(b.starts_with("sonar-slam") || *b == SPLINE)) {
        anyhow::bail!("baselines: `{b}` is not a baseline process (sonar-slam, sonar-slam-prefiltered, smoothing-spline)");
    }
    if o.distortions.len() * o.noises.len() * o.inputs.len() > 1000 {
        anyhow::bail!("the grid has more than 1000 cases");
    }
    Ok(())
}

/// Run the grid.
pub async fn run_accuracy(o: &AccuracyOptions) -> anyhow::Result<Vec<CaseResult>> {
    run_accuracy_timed(o).await.map(|(cases, _)| cases)
}

/// Run the grid and say how long it took.
pub async fn run_accuracy_timed(o: &AccuracyOptions) -> anyhow::Result<(Vec<CaseResult>, GridTiming)> {
    check_options(o)?;
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let t0 = Instant::now();
    let mut api = Api::connect_with_token(&o.server, o.protocol, o.token.as_deref()).await?;
    // Submit every case.
    struct Pending {
        d: u8,
        sigma: f64,
        input: String,
        test: Run,
        snr_db: Option<f64>,
        job: String,
    }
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
                let spec = JobSpec { input: input.clone(), rate_hz: o.rate_hz, compare: o.baselines.clone(), ..Default::default() };
                let job = jobs::submit(&mut api, "sdpgd", &jobs::execute_body(&test_id, Some(&map_id), &spec)).await?;
                pending.push(Pending { d, sigma, input: input.clone(), snr_db: test.report.snr_db, test: test.run, job });
            }
        }
    }
    let submit_s = t0.elapsed().as_secs_f64();
    let total = pending.len();
    let mut out = Vec::new();
    for (i, p) in pending.into_iter().enumerate() {
        let Pending { d, sigma, input, test, snr_db, job } = p;
        if !o.quiet {
            eprintln!("[{}/{total}] distortion {d}, σ = {sigma} m, {input} input: job {job}", i + 1);
        }
        let mut job_seconds = None;
        let mut noise_note = None;
        let scored = async {
            let st = jobs::follow(&mut api, &job, o.quiet).await?;
            job_seconds = job_run_seconds(&st);
            let results = api.results(&job).await?;
            noise_note = results.pointer("/built/noise_note").and_then(|v| v.as_str()).map(str::to_string);
            score::score_results(&test, &results, 0)
        }
        .await;
        let case = match scored {
            Ok((scores, profiles)) => {
                let p = o.out.join(format!("profile_D{d}_s{sigma}_{input}.png"));
                if let Err(e) = plot::profile_png(&p, &profiles, &format!("distortion {d}, σ = {sigma} m, {input} input")) {
                    eprintln!("plot {}: {e}", p.display());
                }
                CaseResult { distortion: d, noise: sigma, input, snr_db, job, scores, error: None, job_seconds, noise_note }
            }
            Err(e) => CaseResult { distortion: d, noise: sigma, input, snr_db, job, scores: vec![], error: Some(format!("{e:#}")), job_seconds, noise_note },
        };
        out.push(case);
    }
    write_outputs(o, &out)?;
    let timing = GridTiming { wall_s: t0.elapsed().as_secs_f64(), submit_s, jobs_s: out.iter().filter_map(|c| c.job_seconds).sum() };
    Ok((out, timing))
}

/// Started-to-finished seconds of a job's status info.
fn job_run_seconds(st: &serde_json::Value) -> Option<f64> {
    let t = |k: &str| st.get(k).and_then(|v| v.as_str()).and_then(sdpgd_server::model::parse_rfc3339);
    Some((t("finished")? - t("started")?) as f64 / 1000.0)
}

fn cell(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.4}")).unwrap_or_default()
}

/// Input variants in the order they first appear.
fn inputs_of(cases: &[CaseResult]) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for c in cases {
        if !v.contains(&c.input) {
            v.push(c.input.clone());
        }
    }
    v
}

/// Sorted distinct values.
fn sorted_distinct<T: PartialOrd + Copy>(it: impl Iterator<Item = T>) -> Vec<T> {
    let mut v: Vec<T> = it.collect();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    v.dedup_by(|a, b| a == b);
    v
}

/// Methods in table order: SDP-GD (both reconstructions), the baselines, the raw measurement last.
fn methods_of(cases: &[CaseResult]) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for c in cases {
        for m in &c.scores {
            if !v.contains(&m.method) {
                v.push(m.method.clone());
            }
        }
    }
    let rank = |m: &str| match m {
        SDPGD_PREDICTED => 0,
        SDPGD_SMOOTHED => 1,
        RAW => 9,
        m if is_published(m) => 8,
        ORACLE => 7,
        SPLINE => 3,
        m if m.starts_with("sonar-slam") => 2,
        _ => 5,
    };
    v.sort_by_key(|m| rank(m));
    v
}

/// The tables (one per input variant) as text.
pub fn tables(cases: &[CaseResult]) -> String {
    let mut s = String::new();
    for input in inputs_of(cases) {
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

/// One of the four scores.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Metric {
    RmseX,
    RmseY,
    RmseDepth,
    R2Depth,
}

impl Metric {
    /// All four, in the order of the thesis' Tables 7-1 to 7-4.
    pub const ALL: [Metric; 4] = [Metric::RmseX, Metric::RmseY, Metric::RmseDepth, Metric::R2Depth];

    /// The value in `m`.
    pub fn of(self, m: &MethodScores) -> Option<f64> {
        match self {
            Metric::RmseX => m.rmse_x,
            Metric::RmseY => m.rmse_y,
            Metric::RmseDepth => m.rmse_depth,
            Metric::R2Depth => m.r2_depth,
        }
    }

    /// What the table shows.
    pub fn title(self) -> &'static str {
        match self {
            Metric::RmseX => "RMSE of x (m)",
            Metric::RmseY => "RMSE of y (m)",
            Metric::RmseDepth => "RMSE of the depth-beam range (m)",
            Metric::R2Depth => "R² of the depth-beam range",
        }
    }

    /// Whether larger is better (R²) rather than smaller (RMSE).
    pub fn higher_is_better(self) -> bool {
        self == Metric::R2Depth
    }
}

fn fmt_sigma(s: f64) -> String {
    format!("{s}")
}

/// One Markdown table of `metric` in the thesis' shape: rows distortion × method, columns
/// input × σ; the best reconstruction per column and distortion in bold (the raw measurement
/// and the oracle smoother, which uses the truth, are reference rows, never bold). Missing values are `—`, failed cases `failed`.
pub fn markdown_table(cases: &[CaseResult], metric: Metric) -> String {
    let inputs = inputs_of(cases);
    let noises = sorted_distinct(cases.iter().map(|c| c.noise));
    let dists = sorted_distinct(cases.iter().map(|c| c.distortion));
    let methods: Vec<String> = methods_of(cases).into_iter().filter(|m| cases.iter().any(|c| c.method(m).and_then(|s| metric.of(s)).is_some())).collect();
    let mut s = String::from("| D | method |");
    for input in &inputs {
        for n in &noises {
            let _ = write!(s, " {input} σ={} |", fmt_sigma(*n));
        }
    }
    s.push_str("\n|---|---|");
    for _ in 0..inputs.len() * noises.len() {
        s.push_str("---:|");
    }
    s.push('\n');
    for d in &dists {
        for m in &methods {
            let _ = write!(s, "| {d} | {m} |");
            for input in &inputs {
                for n in &noises {
                    let case = cases.iter().find(|c| c.distortion == *d && c.noise == *n && &c.input == input);
                    let txt = match case {
                        None => " |".to_string(),
                        Some(c) if c.error.is_some() => " failed |".to_string(),
                        Some(c) => match c.method(m).and_then(|x| metric.of(x)) {
                            None => " — |".to_string(),
                            Some(v) => {
                                let ours = |name: &str| !score::is_unranked(name) && !is_published(name);
                                let best = ours(m)
                                    && c.scores.iter().filter(|o| ours(&o.method)).filter_map(|o| metric.of(o)).all(|o| if metric.higher_is_better() { v >= o } else { v <= o });
                                if best { format!(" **{v:.3}** |") } else { format!(" {v:.3} |") }
                            }
                        },
                    };
                    s.push_str(&txt);
                }
            }
            s.push('\n');
        }
    }
    s
}

/// All four tables (the shape of the thesis' Tables 7-1 to 7-4), each under a `####` heading.
pub fn markdown_tables(cases: &[CaseResult]) -> String {
    let mut s = String::new();
    for (i, m) in Metric::ALL.iter().enumerate() {
        let _ = writeln!(s, "#### Table A-{} ({}; thesis Table 7-{} shape)\n", i + 1, m.title(), i + 1);
        s.push_str(&markdown_table(cases, *m));
        s.push('\n');
    }
    s
}

/// Mean scores of one method at one input and σ, over the distortions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SummaryRow {
    pub input: String,
    pub noise: f64,
    pub method: String,
    /// Scored cases (with a depth RMSE).
    pub n: usize,
    pub mean_rmse_x: Option<f64>,
    pub mean_rmse_y: Option<f64>,
    pub mean_rmse_depth: Option<f64>,
    pub mean_r2_depth: Option<f64>,
    /// Cases where this method's depth RMSE is below the raw measurement's.
    pub below_raw: usize,
    /// Mean SNR of the test passes' ranges, dB (`None` at σ = 0).
    pub mean_snr_db: Option<f64>,
}

fn mean(v: impl Iterator<Item = f64>) -> Option<f64> {
    let (s, n) = v.filter(|x| x.is_finite()).fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// Per input, σ and method: the means over the distortions.
pub fn summary(cases: &[CaseResult]) -> Vec<SummaryRow> {
    let mut out = Vec::new();
    for input in inputs_of(cases) {
        for n in sorted_distinct(cases.iter().map(|c| c.noise)) {
            let cs: Vec<&CaseResult> = cases.iter().filter(|c| c.input == input && c.noise == n && c.error.is_none()).collect();
            for m in methods_of(cases).into_iter().filter(|m| !is_published(m)) {
                let ms: Vec<(&CaseResult, &MethodScores)> = cs.iter().filter_map(|c| c.method(&m).map(|s| (*c, s))).collect();
                if ms.is_empty() {
                    continue;
                }
                let below_raw = ms
                    .iter()
                    .filter(|(c, s)| match (s.rmse_depth, c.method(RAW).and_then(|r| r.rmse_depth)) {
                        (Some(a), Some(b)) => a < b,
                        _ => false,
                    })
                    .count();
                out.push(SummaryRow {
                    input: input.clone(),
                    noise: n,
                    method: m.clone(),
                    n: ms.iter().filter(|(_, s)| s.rmse_depth.is_some()).count(),
                    mean_rmse_x: mean(ms.iter().filter_map(|(_, s)| s.rmse_x)),
                    mean_rmse_y: mean(ms.iter().filter_map(|(_, s)| s.rmse_y)),
                    mean_rmse_depth: mean(ms.iter().filter_map(|(_, s)| s.rmse_depth)),
                    mean_r2_depth: mean(ms.iter().filter_map(|(_, s)| s.r2_depth)),
                    below_raw,
                    mean_snr_db: mean(cs.iter().filter_map(|c| c.snr_db)),
                });
            }
        }
    }
    out
}

/// The summary as a Markdown table.
pub fn summary_markdown(rows: &[SummaryRow]) -> String {
    let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "—".into());
    let mut s = String::from("| input | σ (m) | SNR (dB) | method | RMSE x | RMSE y | RMSE depth | R² depth | depth RMSE below raw |\n|---|---:|---:|---|---:|---:|---:|---:|---:|\n");
    for r in rows {
        let below = if r.method == RAW { "—".to_string() } else { format!("{} / {}", r.below_raw, r.n) };
        let snr = r.mean_snr_db.map(|x| format!("{x:.1}")).unwrap_or_else(|| "∞".into());
        let _ = writeln!(
            s,
            "| {} | {} | {snr} | {} | {} | {} | {} | {} | {below} |",
            r.input,
            fmt_sigma(r.noise),
            r.method,
            f(r.mean_rmse_x),
            f(r.mean_rmse_y),
            f(r.mean_rmse_depth),
            f(r.mean_r2_depth)
        );
    }
    s
}

impl CaseResult {
    /// The depth row's σ_v the service derived (from [`CaseResult::noise_note`]), m.
    pub fn derived_depth_sigma_v(&self) -> Option<f64> {
        let note = self.noise_note.as_deref()?;
        let rest = &note[note.find("depth: sigma_v = ")? + "depth: sigma_v = ".len()..];
        let end = rest.find(|c: char| !(c.is_ascii_digit() || matches!(c, '.' | 'e' | 'E' | '-' | '+'))).unwrap_or(rest.len());
        rest[..end].parse().ok()
    }
}

/// The depth row's σ_v the service derived per case (rows distortion, columns input × σ): at
/// σ = 0 every value above the 1 mm floor is seabed relief the noise estimate took for noise.
pub fn sigma_v_markdown(cases: &[CaseResult]) -> String {
    let inputs = inputs_of(cases);
    let noises = sorted_distinct(cases.iter().map(|c| c.noise));
    let mut s = String::from("| D |");
    for input in &inputs {
        for n in &noises {
            let _ = write!(s, " {input} σ={} |", fmt_sigma(*n));
        }
    }
    s.push_str("\n|---|");
    for _ in 0..inputs.len() * noises.len() {
        s.push_str("---:|");
    }
    s.push('\n');
    for d in sorted_distinct(cases.iter().map(|c| c.distortion)) {
        let _ = write!(s, "| {d} |");
        for input in &inputs {
            for n in &noises {
                let v = cases.iter().find(|c| c.distortion == d && c.noise == *n && &c.input == input).and_then(|c| c.derived_depth_sigma_v());
                let _ = write!(s, " {} |", v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "—".into()));
            }
        }
        s.push('\n');
    }
    s
}

/// The targets of issue 16 per seabed (distortion and input), met or not
/// ([`score::target_table`]; one case per σ, so the "mean over pairs" is that case).
pub fn targets_markdown(cases: &[CaseResult]) -> String {
    let mut seabeds = Vec::new();
    let mut keys = Vec::new();
    for input in inputs_of(cases) {
        for d in sorted_distinct(cases.iter().filter(|c| c.input == input).map(|c| c.distortion)) {
            seabeds.push(format!("D{d} ({input})"));
            keys.push((format!("D{d} ({input})"), d, input.clone()));
        }
    }
    let noises = sorted_distinct(cases.iter().map(|c| c.noise));
    let sonar: Vec<String> = methods_of(cases).into_iter().filter(|m| m.starts_with("sonar-slam")).collect();
    let lookup = |s: &str, n: f64, m: &str| -> Option<f64> {
        let (_, d, input) = keys.iter().find(|k| k.0 == s)?;
        cases.iter().find(|c| c.distortion == *d && &c.input == input && c.noise == n && c.error.is_none())?.method(m)?.rmse_depth
    };
    score::target_table(&seabeds, &noises, &sonar, &lookup)
}

/// What the accuracy section says about how it was made.
#[derive(Clone, Debug, Default)]
pub struct ReportMeta {
    /// The command line that produced the numbers.
    pub command: String,
    /// The machine (see [`machine_description`]).
    pub machine: String,
    /// When (RFC 3339, UTC).
    pub date: String,
    /// How long the grid took.
    pub timing: GridTiming,
    /// Whether the server was embedded in the client process, and its build profile.
    pub server: String,
}

/// "N cores, CPU model, RAM" of this machine, from `std::thread::available_parallelism` and
/// (on Linux) `/proc/cpuinfo` and `/proc/meminfo`.
pub fn machine_description() -> String {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string()));
    let mem = std::fs::read_to_string("/proc/meminfo").ok().and_then(|t| {
        t.lines().find(|l| l.starts_with("MemTotal:")).and_then(|l| l.split_whitespace().nth(1)).and_then(|kb| kb.parse::<f64>().ok()).map(|kb| format!("{:.0} GB RAM", kb / 1048576.0))
    });
    let mut s = format!("{cores} cores");
    if let Some(c) = cpu {
        let _ = write!(s, " ({c})");
    }
    if let Some(m) = mem {
        let _ = write!(s, ", {m}");
    }
    let _ = write!(s, ", {} {}", std::env::consts::OS, std::env::consts::ARCH);
    s
}

/// The title and introduction of `docs/validation.md` (above the generated sections).
pub const VALIDATION_INTRO: &str = "# Validation\n\n\
This file is generated; do not edit the sections between the `BEGIN GENERATED` / `END GENERATED`\n\
markers by hand. It holds the accuracy of the service's SDP-GD reconstruction and of the sonar-SLAM\n\
baseline, scored against ground truth, in two sections, each written by one command:\n\n\
- **accuracy** — simulated runs over the thesis' grid (distortion × noise σ × input), the shape of\n  \
the thesis' Tables 7-1 to 7-4:\n  \
`cargo run --release -p sdpgd-client --bin sdpgd -- accuracy --embedded --out accuracy-out --report docs/validation.md`\n\
- **recorded** — the recorded thesis runs in `../shared/data/thesis-runs/`:\n  \
`cargo run --release -p sdpgd-client --bin sdpgd -- validate --report docs/validation.md`\n\n\
Either command rewrites only its own section. Speed numbers are in `docs/benchmarks.md`.\n";

/// Write `body` as the `accuracy` section of `path`, with [`VALIDATION_INTRO`] above the
/// sections when the file has no title yet.
pub fn write_report(path: &Path, body: &str) -> anyhow::Result<()> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => anyhow::bail!("reading {}: {e}", path.display()),
    };
    if !text.trim_start().starts_with("# ") {
        let joined = if text.trim().is_empty() { VALIDATION_INTRO.to_string() } else { format!("{VALIDATION_INTRO}\n{}", text.trim_start()) };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        std::fs::write(path, joined).with_context(|| format!("writing {}", path.display()))?;
    }
    crate::report::write_section(path, "accuracy", body)
}

fn find<'a>(rows: &'a [SummaryRow], input: &str, noise: f64, method: &str) -> Option<&'a SummaryRow> {
    rows.iter().find(|r| r.input == input && r.noise == noise && r.method == method)
}

/// The generated discussion: what the numbers show, computed from them.
fn findings(cases: &[CaseResult], rows: &[SummaryRow]) -> String {
    let mut s = String::new();
    let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "—".into());
    let failed = cases.iter().filter(|c| c.error.is_some()).count();
    if failed > 0 {
        let _ = writeln!(s, "- **{failed} of {} cases failed** (see `accuracy.csv` for the errors); they are left out of the means.", cases.len());
    }
    for input in inputs_of(cases) {
        let mut parts = Vec::new();
        for n in sorted_distinct(cases.iter().map(|c| c.noise)) {
            let (Some(p), Some(raw)) = (find(rows, &input, n, SDPGD_PREDICTED), find(rows, &input, n, RAW)) else { continue };
            let others: Vec<String> = methods_of(cases)
                .iter()
                .filter(|m| *m != SDPGD_PREDICTED && *m != RAW)
                .filter_map(|m| find(rows, &input, n, m).map(|r| format!("{m} {}", f(r.mean_rmse_depth))))
                .collect();
            parts.push(format!("σ = {n}: C_k x̄_k {} ({} of {} below raw), {}, raw {}", f(p.mean_rmse_depth), p.below_raw, p.n, others.join(", "), f(raw.mean_rmse_depth)));
        }
        if !parts.is_empty() {
            let _ = writeln!(s, "- Depth RMSE, {input} input, mean over distortions (m): {}.", parts.join("; "));
        }
    }
    // SDP-GD against each baseline, case by case.
    for b in methods_of(cases).iter().filter(|m| m.starts_with("sonar-slam")) {
        let (mut wins, mut total) = (0, 0);
        for c in cases.iter().filter(|c| c.error.is_none()) {
            if let (Some(a), Some(x)) = (c.method(SDPGD_PREDICTED).and_then(|m| m.rmse_depth), c.method(b).and_then(|m| m.rmse_depth)) {
                total += 1;
                if a < x {
                    wins += 1;
                }
            }
        }
        if total > 0 {
            let per: Vec<String> = sorted_distinct(cases.iter().map(|c| c.noise))
                .into_iter()
                .map(|n| {
                    let cs: Vec<(f64, f64)> = cases
                        .iter()
                        .filter(|c| c.noise == n && c.error.is_none())
                        .filter_map(|c| Some((c.method(SDPGD_PREDICTED)?.rmse_depth?, c.method(b)?.rmse_depth?)))
                        .collect();
                    format!("σ = {n}: {} of {}", cs.iter().filter(|(a, x)| a < x).count(), cs.len())
                })
                .collect();
            let _ = writeln!(s, "- SDP-GD (C_k x̄_k) has a lower depth RMSE than {b} in {wins} of {total} cases ({}).", per.join(", "));
        }
    }
    // Positions.
    let px = mean(cases.iter().filter_map(|c| c.method(SDPGD_PREDICTED).and_then(|m| m.rmse_x)));
    let py = mean(cases.iter().filter_map(|c| c.method(SDPGD_PREDICTED).and_then(|m| m.rmse_y)));
    let sx = mean(cases.iter().filter_map(|c| c.method(SONAR_SLAM).and_then(|m| m.rmse_x)));
    let sy = mean(cases.iter().filter_map(|c| c.method(SONAR_SLAM).and_then(|m| m.rmse_y)));
    let _ = writeln!(s, "- Position RMSE, mean over all cases (m): SDP-GD x {} y {}; sonar-SLAM x {} y {}.", f(px), f(py), f(sx), f(sy));
    s
}

/// How a job samples, in words: the recorded samples, or the thesis' uniform grid.
pub fn sampling_words(rate_hz: Option<f64>) -> String {
    match rate_hz {
        None => "the samples as recorded (the depth beam's own time stamps, no resampling)".to_string(),
        Some(r) => format!("a uniform {r} Hz grid (anti-aliased resampling, the thesis' mode)"),
    }
}

/// The `accuracy` section of `docs/validation.md`: how it was made, the thesis' published
/// numbers (or why they are absent), the four tables, the means over distortions, and a
/// discussion whose numbers are computed from `cases`.
pub fn report_markdown(cases: &[CaseResult], o: &AccuracyOptions, meta: &ReportMeta) -> String {
    let rows = summary(cases);
    let mut s = String::new();
    let _ = writeln!(s, "## Accuracy on simulated runs (`sdpgd accuracy`)\n");
    let _ = writeln!(s, "Generated by\n\n```text\n{}\n```\n", meta.command);
    let _ = writeln!(
        s,
        "on {} — {}; server: {}. Grid: {} cases (distortion {} × σ {} m × input {}), {} s passes, seed {}, \
         {}, the service's default problem options otherwise (rows x, y, depth; noise scales chosen by the evidence). \
         Wall time of the whole grid **{:.0} s** (simulating and submitting {:.0} s; the jobs' own run time summed \
         over the server's workers {:.0} s).\n",
        meta.machine,
        meta.date,
        meta.server,
        cases.len(),
        o.distortions.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", "),
        o.noises.iter().map(|n| fmt_sigma(*n)).collect::<Vec<_>>().join(", "),
        o.inputs.join(", "),
        o.duration,
        o.seed,
        sampling_words(o.rate_hz),
        meta.timing.wall_s,
        meta.timing.submit_s,
        meta.timing.jobs_s,
    );
    s.push_str(
        "**How each case is made.** Two straight 1 m/s passes of the simulated ROV over one seabed (fBm Perlin \
         noise with domain warping at the given distortion level; a different seabed seed per level): the first \
         (seed s) makes the sonar-SLAM map, the second (seed s+1) is the test run. Range noise N(0, σ) on every \
         beam; the reference input is the velocity command, the control input the thruster commands. One \
         `sdpgd` job per case with the baselines in `compare`.\n\n\
         **Scoring.** Against the simulator's ground truth (true position; noise-free range of the depth beam), \
         at the problem's sample times, not against the noisy measurement as the thesis did. `sdpgd (C_k x̄_k)` is \
         the thesis' reconstruction (output map on the nominal state), `sdpgd (smoothed)` the output map on the \
         smoothed state; `raw measurement` is the noisy range itself, the reference any reconstruction has to \
         beat. R² is the squared Pearson correlation. Bold: the best reconstruction in its column and distortion.\n\n\
         ",
    );
    if cases.iter().any(|c| c.scores.iter().any(|m| is_published(&m.method))) {
        s.push_str(
            "**Thesis' published numbers.** The rows `thesis: <method>` in the tables are the published values \
             (`--published`), beside ours for the same distortion, σ and input; they were scored against the noisy \
             measurement (see (1) below), so they are shown, not ranked.\n\n",
        );
    } else {
        s.push_str(
            "**Thesis' published numbers.** Not available here: the thesis text and its Tables 7-1 to 7-4 are neither in \
             this repository nor in `../shared` (its docs, `data/thesis-runs/README.md` and \
             `data/reference-problems/results.json` hold no per-case RMSE or R² values), so the tables below stand \
             alone; none are invented. Given them as a CSV file (`sdpgd accuracy --published FILE`, columns \
             `input,noise,distortion,method,rmse_x,rmse_y,rmse_depth,r2_depth`), the tables show them beside ours.\n\n",
        );
    }
    if cases.iter().any(|c| c.method(SONAR_SLAM_PREFILTERED).is_some()) {
        s.push_str(
            "**Pre-filter variant.** `sonar-slam-prefiltered` is the baseline with the 4th-order Butterworth low-pass \
             (zero phase, the estimator's default cutoff 0.1 Hz at the map run's sample rate) on the map run's ranges \
             before the map is built; `sonar-slam` uses the raw ranges. Both run in the service, in the same job as \
             SDP-GD (`compare`).\n\n",
        );
    } else {
        s.push_str(
            "**Pre-filter variant.** Not in these tables: the server that made them did not offer \
             `sonar-slam-prefiltered` (the baseline with the Butterworth pre-filter), so only the raw-map baseline ran.\n\n",
        );
    }
    let _ = writeln!(s, "### Means over the distortions\n");
    s.push_str(&summary_markdown(&rows));
    let _ = writeln!(s, "\n### Targets (issue 16)\n");
    s.push_str(TARGETS_NOTE);
    s.push_str(&targets_markdown(cases));
    let _ = writeln!(s, "\n### What the numbers show\n");
    s.push_str(&findings(cases, &rows));
    s.push('\n');
    s.push_str(DISCUSSION);
    if cases.iter().any(|c| c.derived_depth_sigma_v().is_some()) {
        let _ = writeln!(s, "\nThe depth row's σ_v (m) the service derived for each case (`results.built.noise_note`):\n");
        s.push_str(&sigma_v_markdown(cases));
    }
    let _ = writeln!(s, "\n### Tables in the thesis' shape\n");
    let _ = writeln!(s, "Columns: input variant and range noise σ (m); rows: distortion level D and method. Plots (`profile_*.png`, `rmse_vs_noise_*.png`, `r2_vs_noise_*.png`) and `accuracy.csv` are in the `--out` folder.\n");
    s.push_str(&markdown_tables(cases));
    s
}

/// How the target table is read (accuracy and validate).
pub const TARGETS_NOTE: &str = "\
Each target of issue 16 per seabed, on the depth RMSE against the truth. SDP-GD is `sdpgd (smoothed)`, \
the reconstruction the service grids as its map (C_k x̄_k has its own rows in the tables). `raw` is the noisy range at the sample times; `oracle` the smoothing \
spline of the raw range with its λ chosen against the truth (it uses the truth: a bound, never a \
competitor); `smoothing-spline` the service's process of that name (λ by the marginal likelihood, \
no truth). A cell says `met`, or how many σ miss and the worst ratio; `—`: nothing to judge.\n\n";

/// The fixed part of the discussion: why these numbers differ from the thesis', what the
/// simulated seabeds are, and how the default chooses the noise scales (the σ_v table under it
/// and the target table above are generated).
const DISCUSSION: &str = "\
**Where and why this differs from the thesis.** (1) *Scoring*: the thesis scored against the noisy \
measurement and dead-reckoned positions, so its depth RMSE at σ = 0.5 and 1.0 is dominated by the \
noise it added; here the truth is the simulator's, so a reconstruction that removes noise scores \
below σ. With the samples as recorded (the default) the sample times are the depth beam's own time \
stamps, so the `raw measurement` row is the noisy sample itself and its RMSE is about σ; with \
`--rate-hz` it is the range linearly interpolated to a uniform grid, which averages two neighbouring \
samples (about 0.8·σ). (2) *Noise scales*: the thesis used Σ_x = 5·I, σ_v = 0.01 at every noise level \
(method note §8: with those scales C_k x̄_k stays about 1 m from the truth); the service chooses them \
for each run by the evidence (`noise: \"evidence\"`, the default): σ_v, the output-map prior's Σ_η \
and Σ_θ0 per row by exact type-II maximum likelihood (Kalman prediction-error decomposition, \
`estimator::evidence`), Σ_x scaled to at most 1e-4 of σ_v². (3) *Simulator*: our Fossen-style ROV \
over seabeds built the way the thesis built its Blender seabeds, fractal Perlin noise (10 octaves \
of detail, roughness 0.5) with a domain warp that grows with the distortion level, so that a higher \
level is rougher (shorter correlation length), not taller; its scale (0.08 texture units per \
metre), warp (0.5 per level) and amplitude law A(D) = A∞·(1 − (1 − a₀)·e^(−D)) (A∞ = 4.8 m, a₀ = \
0.56: the unwarped D0 has about half the relief of the warped levels) are calibrated on the shared \
recordings (`client/src/sim/seabed.rs`; section *Seabeds* compares relief std and semivariograms). \
A simulated level has the recorded level's statistics, not its surface. (4) *Positions*: SDP-GD and \
the baseline both start from dead reckoning of the DVL and IMU, so x and y errors are small over a \
55 s pass (centimetres to decimetres) and much alike. (5) *R²*: every level has relief (D0 too), so \
R² is defined everywhere; it rewards following the relief's shape and ignores a constant offset, \
so read it beside the RMSE. (6) *Pre-filter*: the Butterworth pre-filter (cutoff 0.1 Hz, i.e. \
features longer than about 10 m at 1 m/s) removes noise from the map and with it the relief \
shorter than that: it helps the baseline where the noise exceeds the relief it removes (high σ, \
most of all on the smoother low levels) and makes it worse wherever the relief dominates (low σ \
on every level); the tables show where the two cross. (7) *Inputs*: the reference and control passes of a case are the same simulated \
trajectories (same seeds) recorded with a different input, so their differences isolate the input \
variant; the x row is where it shows.\n\n\
**Low noise (σ ≤ 0.1): relief against noise.** The default estimates on every depth-beam sample \
as recorded (6.67 Hz, 0.15 m apart at 1 m/s), with no low-pass before the estimator and the model \
on a 2 Hz grid brought to the sample times. The simulated relief is correlated over metres at low \
levels and over about a metre at the roughest (section *Seabeds*), i.e. over several samples, so a \
smoother can follow it; how far the map may follow it is the output-map prior's step variance Σ_η, \
which the evidence chooses with σ_v. At σ = 0 the evidence should put σ_v at its 1 mm floor and the \
map reproduce the samples (target ≤ 0.005 m); at σ = 0.01 and 0.1 the question is whether it tells \
the relief between samples from the noise. The target table above says where that holds; the \
table below is the depth row's σ_v the evidence chose per case. The `smoothing-spline` row is the \
classical answer to the same question (a cubic smoothing spline of the range, λ by the marginal \
likelihood) and the `oracle smoother` row the best that spline could do with λ chosen against the \
truth. Callers who know their sensor's noise can pass `measurement_std`.\n";

fn write_outputs(o: &AccuracyOptions, cases: &[CaseResult]) -> anyhow::Result<()> {
    let mut csv = String::from("input,distortion,noise,snr_db,method,rmse_x,rmse_y,rmse_depth,r2_depth,n_depth,job,job_seconds,error\n");
    for c in cases {
        if c.scores.is_empty() {
            let _ = writeln!(csv, "{},{},{},{},,,,,,,{},{},\"{}\"", c.input, c.distortion, c.noise, cell(c.snr_db), c.job, cell(c.job_seconds), c.error.clone().unwrap_or_default().replace('"', "'"));
        }
        for m in &c.scores {
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{},{},{},{},{},{},{},",
                c.input,
                c.distortion,
                c.noise,
                cell(c.snr_db),
                m.method,
                cell(m.rmse_x),
                cell(m.rmse_y),
                cell(m.rmse_depth),
                cell(m.r2_depth),
                m.n_depth,
                c.job,
                cell(c.job_seconds)
            );
        }
    }
    std::fs::write(o.out.join("accuracy.csv"), csv)?;
    std::fs::write(o.out.join("tables.txt"), tables(cases))?;
    std::fs::write(o.out.join("tables.md"), format!("{}\n{}", summary_markdown(&summary(cases)), markdown_tables(cases)))?;
    std::fs::write(o.out.join("accuracy.json"), serde_json::to_vec_pretty(cases)?)?;
    // RMSE and R² of the depth row against noise, mean over distortions, per method and input.
    let rows = summary(cases);
    for input in inputs_of(cases) {
        let noises = sorted_distinct(cases.iter().filter(|c| c.input == input).map(|c| c.noise));
        let methods = methods_of(cases);
        for (metric, file, title, ylab) in [
            (Metric::RmseDepth, "rmse_vs_noise", "depth RMSE vs noise", "depth RMSE vs ground truth (m)"),
            (Metric::R2Depth, "r2_vs_noise", "depth R² vs noise", "R² of the depth-beam range"),
        ] {
            let series: Vec<(String, Vec<f64>)> = methods
                .iter()
                .map(|m| {
                    let v = noises
                        .iter()
                        .map(|n| {
                            find(&rows, &input, *n, m)
                                .and_then(|r| if metric == Metric::RmseDepth { r.mean_rmse_depth } else { r.mean_r2_depth })
                                .unwrap_or(f64::NAN)
                        })
                        .collect();
                    (m.clone(), v)
                })
                .filter(|(_, v): &(String, Vec<f64>)| v.iter().any(|x| x.is_finite()))
                .collect();
            let p = o.out.join(format!("{file}_{input}.png"));
            if let Err(e) = plot::lines_png(&p, &noises, &series, &format!("{title}, {input} input (mean over distortions)"), "range noise σ (m)", ylab) {
                eprintln!("plot {}: {e}", p.display());
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(method: &str, x: Option<f64>, z: f64, r2: f64) -> MethodScores {
        MethodScores { method: method.into(), rmse_x: x, rmse_y: x, rmse_depth: Some(z), r2_depth: Some(r2), n_depth: 100 }
    }

    fn case(d: u8, n: f64, input: &str, sdpgd: f64, raw: f64) -> CaseResult {
        CaseResult {
            distortion: d,
            noise: n,
            input: input.into(),
            snr_db: None,
            job: format!("j{d}{n}"),
            scores: vec![ms(SDPGD_PREDICTED, Some(0.1), sdpgd, 0.9), ms(SONAR_SLAM, Some(0.2), 0.5, 0.5), ms(RAW, None, raw, 0.8)],
            error: None,
            job_seconds: Some(1.0),
            noise_note: None,
        }
    }

    #[test]
    fn published_values_sit_beside_ours_unranked_and_bad_files_name_the_line() {
        let mut cases = vec![case(0, 0.1, "reference", 0.05, 0.1), case(4, 0.1, "reference", 0.3, 0.1)];
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("published.csv");
        std::fs::write(&p, "input,noise,distortion,method,rmse_x,rmse_y,rmse_depth,r2_depth\nreference,0.1,4,sdpgd,0.02,,0.01,0.99\n").unwrap();
        assert_eq!(merge_published(&mut cases, &p).unwrap(), 1);
        let t = markdown_table(&cases, Metric::RmseDepth);
        let row = t.lines().find(|l| l.starts_with("| 4 | thesis: sdpgd")).unwrap_or_else(|| panic!("{t}"));
        assert!(row.contains(" 0.010 |") && !row.contains("**"), "shown, never bold: {row}");
        // Ours stays the best of ours at D 4 (sdpgd 0.3 beats sonar-slam 0.5), though 0.01 is smaller.
        assert!(t.lines().any(|l| l.starts_with("| 4 | sdpgd (C_k x̄_k) | **0.300**")), "{t}");
        assert!(summary(&cases).iter().all(|r| !r.method.starts_with(PUBLISHED_PREFIX)), "not in the means");
        for (text, wants) in [
            ("input,noise,method\n", "line 1"),
            ("input,noise,distortion,method,rmse_x,rmse_y,rmse_depth,r2_depth\nreference,0.1,7,sdpgd,,,0.1,\n", "line 2: no case"),
            ("input,noise,distortion,method,rmse_x,rmse_y,rmse_depth,r2_depth\nreference,0.1,0,sdpgd,,,deep,\n", "line 2, column `rmse_depth`"),
        ] {
            std::fs::write(&p, text).unwrap();
            let e = merge_published(&mut cases, &p).unwrap_err().to_string();
            assert!(e.contains(wants), "{e}");
        }
    }

    #[test]
    fn tables_have_the_thesis_shape() {
        let cases = vec![case(0, 0.1, "reference", 0.05, 0.1), case(0, 0.5, "reference", 0.2, 0.5), case(4, 0.1, "reference", 0.3, 0.1), case(4, 0.5, "reference", 0.6, 0.5), case(0, 0.1, "control", 0.05, 0.1)];
        let t = markdown_table(&cases, Metric::RmseDepth);
        let lines: Vec<&str> = t.lines().collect();
        // header, separator, 2 distortions × 3 methods
        assert_eq!(lines.len(), 2 + 2 * 3, "{t}");
        assert_eq!(lines[0].matches('|').count(), 2 + 2 * 2 + 1, "D, method and input × σ columns: {t}");
        assert!(lines[0].contains("reference σ=0.1") && lines[0].contains("control σ=0.5"));
        // D 0, sdpgd row: best (bold) at reference 0.1; missing control 0.5 case is blank.
        assert!(lines[2].starts_with("| 0 | sdpgd (C_k x̄_k) | **0.050** | **0.200** | **0.050** | |"), "{}", lines[2]);
        // The raw row is never bold; x has no raw row.
        assert!(!t.lines().find(|l| l.contains(RAW)).unwrap().contains("**"));
        assert!(!markdown_table(&cases, Metric::RmseX).contains(RAW));
        // D 4, σ 0.5: sonar-slam 0.5 beats sdpgd 0.6.
        let d4 = t.lines().find(|l| l.starts_with("| 4 | sonar-slam")).unwrap();
        assert!(d4.contains("**0.500**"), "{d4}");
        let all = markdown_tables(&cases);
        assert_eq!(all.matches("#### Table A-").count(), 4);
    }

    #[test]
    fn summary_counts_cases_below_the_raw_measurement() {
        let cases = vec![case(0, 0.1, "reference", 0.05, 0.1), case(4, 0.1, "reference", 0.3, 0.1)];
        let rows = summary(&cases);
        let p = find(&rows, "reference", 0.1, SDPGD_PREDICTED).unwrap();
        assert_eq!((p.n, p.below_raw), (2, 1));
        assert!((p.mean_rmse_depth.unwrap() - 0.175).abs() < 1e-12);
        let md = summary_markdown(&rows);
        assert!(md.contains("| reference | 0.1 | ∞ | sdpgd (C_k x̄_k) | 0.100 | 0.100 | 0.175 | 0.900 | 1 / 2 |"), "{md}");
    }

    #[test]
    fn failed_cases_are_shown_and_counted() {
        let mut c = case(2, 0.5, "reference", 0.1, 0.5);
        c.scores.clear();
        c.error = Some("job ended failed".into());
        let cases = vec![case(0, 0.5, "reference", 0.1, 0.5), c];
        assert!(markdown_table(&cases, Metric::RmseDepth).contains("| 2 | sdpgd (C_k x̄_k) | failed |"));
        let md = report_markdown(&cases, &AccuracyOptions::default(), &ReportMeta::default());
        assert!(md.contains("1 of 2 cases failed"), "{md}");
    }

    #[test]
    fn options_are_checked_with_the_field() {
        let bad = |f: &dyn Fn(&mut AccuracyOptions)| {
            let mut o = AccuracyOptions::default();
            f(&mut o);
            check_options(&o).unwrap_err().to_string()
        };
        assert!(bad(&|o| o.inputs = vec!["thrust".into()]).contains("inputs"));
        assert!(bad(&|o| o.distortions = vec![13]).contains("distortions"));
        assert!(bad(&|o| o.noises = vec![-0.1]).contains("noises"));
        assert!(bad(&|o| o.duration = 1.0).contains("duration"));
        assert!(check_options(&AccuracyOptions::default()).is_ok());
    }

    #[test]
    fn report_writes_the_title_once_and_keeps_other_sections() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("validation.md");
        crate::report::write_section(&p, "recorded", "recorded body").unwrap();
        write_report(&p, "accuracy body 1").unwrap();
        write_report(&p, "accuracy body 2").unwrap();
        let t = std::fs::read_to_string(&p).unwrap();
        assert!(t.starts_with("# Validation\n"), "{t}");
        assert_eq!(t.matches("# Validation").count(), 1);
        assert!(t.contains("recorded body") && t.contains("accuracy body 2") && !t.contains("accuracy body 1"));
    }
}
