//! `sdpgd survey`: a simulated lawnmower survey gridded by the service from each sounding set
//! (`grid.soundings`: `all`, `estimated`, `measured`, `vertical`), every grid scored against the
//! simulator's true seabed on the same cells.
//!
//! Per grid, over the cells with an elevation (the covered cells):
//!
//! ```text
//! coverage = covered cells / cells of the surveyed box (the track's bounding box)
//! bias     = mean(ẑ_c − z_true(c)),  RMSE = √mean((ẑ_c − z_true(c))²)
//! within kσ = share of covered cells with |ẑ_c − z_true(c)| ≤ k·σ̂_c   (k = 1, 2; calibration)
//! ```
//!
//! z_true(c) is [`crate::sim::seabed::Seabed::height`] at the cell centre (NED z, down, like the
//! grid's elevation). The job runs through the real service (REST or gRPC, an embedded server
//! with `--embedded`), the same path as any client's.

use std::time::Instant;

use anyhow::{Context, bail};
use serde::Serialize;
use serde_json::{Value, json};

use crate::api::{Api, Protocol};
use crate::jobs;
use crate::sim::mission::Mission;
use crate::sim::seabed::{Seabed, SeabedParams};
use crate::sim::sensors::SensorParams;
use crate::sim::{SimConfig, simulate};

/// The sounding sets compared, in report order.
pub const SETS: [&str; 4] = ["all", "estimated", "measured", "vertical"];

/// What to simulate and how to grid it.
#[derive(Clone, Debug)]
pub struct SurveyOptions {
    pub server: String,
    pub protocol: Protocol,
    pub token: Option<String>,
    pub distortion: u8,
    /// Range noise σ, m.
    pub noise: f64,
    pub seed: u64,
    pub tracks: usize,
    pub track_length: f64,
    pub track_spacing: f64,
    /// Grid cell size, m.
    pub cell_size: f64,
    pub quiet: bool,
}

impl Default for SurveyOptions {
    fn default() -> Self {
        SurveyOptions {
            server: "http://127.0.0.1:8080".into(),
            protocol: Protocol::Rest,
            token: None,
            distortion: 4,
            noise: 0.1,
            seed: 1,
            tracks: 4,
            track_length: 40.0,
            track_spacing: 5.0,
            cell_size: 1.0,
            quiet: false,
        }
    }
}

/// One grid's scores against the truth.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GridScore {
    /// `grid.soundings` of the job.
    pub soundings: String,
    pub job: String,
    pub cells: usize,
    pub covered: usize,
    pub coverage: f64,
    pub rmse: f64,
    pub bias: f64,
    pub within_1_sigma: f64,
    pub within_2_sigma: f64,
    /// The job's run time, s (started → finished).
    pub job_seconds: Option<f64>,
}

/// The survey's setup and every grid's score.
#[derive(Clone, Debug, Serialize)]
pub struct SurveyReport {
    pub run: String,
    pub duration_s: f64,
    pub extent: [f64; 4],
    pub grids: Vec<GridScore>,
    pub wall_s: f64,
}

fn check(o: &SurveyOptions) -> anyhow::Result<()> {
    if !(o.noise.is_finite() && o.noise >= 0.0) {
        bail!("--noise: must be a non-negative σ in m");
    }
    if !(o.cell_size.is_finite() && o.cell_size > 0.0) {
        bail!("--cell-size: must be a positive size in m");
    }
    if o.tracks == 0 || !(o.track_length > 0.0) || !(o.track_spacing > 0.0) {
        bail!("--tracks, --track-length, --track-spacing: must be positive");
    }
    Ok(())
}

/// The box the vehicle flew over, padded by `pad` m: `[x_min, x_max, y_min, y_max]` (NED).
fn track_box(run: &sdpgd_server::runs::Run, pad: f64) -> anyhow::Result<[f64; 4]> {
    let p = run.ground_truth.as_ref().and_then(|g| g.position.as_ref()).context("the simulated run has no true positions")?;
    let (xs, ys) = (p.column(0), p.column(1));
    let lo_hi = |v: &[f64]| v.iter().filter(|x| x.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x)));
    let ((x0, x1), (y0, y1)) = (lo_hi(&xs), lo_hi(&ys));
    Ok([x0 - pad, x1 + pad, y0 - pad, y1 + pad])
}

/// Score a result document's `grid` (nx, ny, x_min, y_min, cell_size, elevation and
/// uncertainty with nulls for empty cells) against the seabed: (cells, covered, RMSE, bias,
/// within 1σ, within 2σ).
pub fn score_grid(grid: &Value, seabed: &Seabed) -> anyhow::Result<(usize, usize, f64, f64, f64, f64)> {
    let uint = |k: &str| grid.get(k).and_then(Value::as_u64).map(|v| v as usize).with_context(|| format!("grid without {k}"));
    let float = |k: &str| grid.get(k).and_then(Value::as_f64).with_context(|| format!("grid without {k}"));
    let floats = |k: &str| -> anyhow::Result<Vec<f64>> {
        Ok(grid.get(k).and_then(Value::as_array).with_context(|| format!("grid without {k}"))?.iter().map(|v| v.as_f64().unwrap_or(f64::NAN)).collect())
    };
    let (nx, ny, x_min, y_min, cell) = (uint("nx")?, uint("ny")?, float("x_min")?, float("y_min")?, float("cell_size")?);
    let (elevation, uncertainty) = (floats("elevation")?, floats("uncertainty")?);
    if elevation.len() != nx * ny || uncertainty.len() != nx * ny {
        bail!("grid of {nx} × {ny} with {} elevations", elevation.len());
    }
    let (mut covered, mut se, mut sum, mut w1, mut w2) = (0usize, 0.0, 0.0, 0usize, 0usize);
    for j in 0..ny {
        for i in 0..nx {
            let c = j * nx + i;
            let z = elevation[c];
            if !z.is_finite() {
                continue;
            }
            let truth = seabed.height(x_min + (i as f64 + 0.5) * cell, y_min + (j as f64 + 0.5) * cell);
            let e = z - truth;
            covered += 1;
            se += e * e;
            sum += e;
            let s = uncertainty[c];
            w1 += usize::from(e.abs() <= s);
            w2 += usize::from(e.abs() <= 2.0 * s);
        }
    }
    if covered == 0 {
        bail!("the grid covers no cell");
    }
    let c = covered as f64;
    Ok((nx * ny, covered, (se / c).sqrt(), sum / c, w1 as f64 / c, w2 as f64 / c))
}

/// Simulate, grid each sounding set through the service, score.
pub async fn run_survey(o: &SurveyOptions) -> anyhow::Result<SurveyReport> {
    check(o)?;
    let t0 = Instant::now();
    let legs = o.tracks as f64 * o.track_length + (o.tracks as f64 - 1.0) * o.track_spacing * 2.5;
    let config = SimConfig {
        name: Some(format!("survey-D{}-s{}-seed{}", o.distortion, o.noise, o.seed)),
        seed: o.seed,
        duration: legs + 30.0,
        mission: Mission::lawnmower(o.tracks, o.track_length, o.track_spacing),
        seabed: SeabedParams { distortion: o.distortion, seed: o.seed as u32, ..Default::default() },
        sensors: SensorParams { range_std: o.noise, ..Default::default() },
        ..Default::default()
    };
    let sim = simulate(&config).map_err(|e| anyhow::anyhow!("{e}"))?;
    let extent = track_box(&sim.run, 3.0)?;
    let mut api = Api::connect_with_token(&o.server, o.protocol, o.token.as_deref()).await?;
    let run_id = jobs::upload(&mut api, &sim.run).await?;
    let mut pending = Vec::new();
    for set in SETS {
        let mut body = jobs::execute_body(&run_id, None, &jobs::JobSpec { settings: Some(json!({"posterior": true})), ..Default::default() });
        body["grid"] = json!({"cell_size": o.cell_size, "extent": extent, "soundings": set});
        pending.push((set, jobs::submit(&mut api, "sdpgd", &body).await?));
    }
    let mut grids = Vec::new();
    for (set, job) in pending {
        let st = jobs::follow(&mut api, &job, o.quiet).await?;
        let results = api.results(&job).await?;
        let grid = results.get("grid").filter(|g| g.is_object()).with_context(|| format!("job {job} ({set}) made no grid: {}", results["grid_error"]))?;
        let (cells, covered, rmse, bias, w1, w2) = score_grid(grid, &sim.seabed)?;
        let t = |k: &str| st.get(k).and_then(|v| v.as_str()).and_then(sdpgd_server::model::parse_rfc3339);
        let job_seconds = t("finished").zip(t("started")).map(|(b, a)| (b - a) as f64 / 1000.0);
        grids.push(GridScore {
            soundings: set.into(),
            job,
            cells,
            covered,
            coverage: covered as f64 / cells as f64,
            rmse,
            bias,
            within_1_sigma: w1,
            within_2_sigma: w2,
            job_seconds,
        });
    }
    Ok(SurveyReport { run: sim.run.name.clone(), duration_s: config.duration, extent, grids, wall_s: t0.elapsed().as_secs_f64() })
}

/// The report as a Markdown table.
pub fn markdown(r: &SurveyReport) -> String {
    let mut s = format!(
        "Run `{}` ({:.0} s simulated), grid extent x {:.1}…{:.1} m, y {:.1}…{:.1} m.\n\n| soundings | covered cells | coverage | RMSE (m) | bias (m) | within 1σ | within 2σ | job (s) |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n",
        r.run, r.duration_s, r.extent[0], r.extent[1], r.extent[2], r.extent[3]
    );
    for g in &r.grids {
        s.push_str(&format!(
            "| {} | {} / {} | {:.1} % | {:.3} | {:+.3} | {:.0} % | {:.0} % | {} |\n",
            g.soundings,
            g.covered,
            g.cells,
            100.0 * g.coverage,
            g.rmse,
            g.bias,
            100.0 * g.within_1_sigma,
            100.0 * g.within_2_sigma,
            g.job_seconds.map(|t| format!("{t:.1}")).unwrap_or_else(|| "–".into())
        ));
    }
    s
}
