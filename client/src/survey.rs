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
    /// covered / cells: cells with a sounding inside (the gridder fills no other).
    pub coverage: f64,
    /// Cells within the search radius of a sounding (the coverage a radius fill would claim).
    pub reached: usize,
    pub rmse: f64,
    pub bias: f64,
    pub within_1_sigma: f64,
    pub within_2_sigma: f64,
    pub mean_uncertainty: f64,
    pub mean_spread: f64,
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
    /// The depth beam's ranges of the first job, SDP-GD against the raw measurement.
    pub depth_beam: Option<BeamCheck>,
    pub wall_s: f64,
}

/// How far the SDP-GD depth-beam ranges are from the measured ones and from the truth (RMS over
/// the samples where all three are finite; the profile's vertical-mapped seabed z, so range
/// differences): why the `all` and `measured` grids are (or are not) alike.
#[derive(Clone, Debug, Serialize)]
pub struct BeamCheck {
    pub samples: usize,
    /// RMS of SDP-GD smoothed − measured.
    pub estimated_minus_measured: f64,
    /// RMS of SDP-GD smoothed − truth and of measured − truth.
    pub estimated_rmse: f64,
    pub measured_rmse: f64,
}

/// [`BeamCheck`] of a result document's `profile`.
pub fn beam_check(results: &Value) -> Option<BeamCheck> {
    let p = results.get("profile")?;
    let col = |k: &str| -> Option<Vec<f64>> { Some(p.get(k)?.as_array()?.iter().map(|v| v.as_f64().unwrap_or(f64::NAN)).collect()) };
    let (e, m, t) = (col("seabed_z_smoothed")?, col("seabed_z_measured")?, col("seabed_z_truth")?);
    let (mut n, mut em, mut et, mut mt) = (0usize, 0.0, 0.0, 0.0);
    for k in 0..e.len().min(m.len()).min(t.len()) {
        if e[k].is_finite() && m[k].is_finite() && t[k].is_finite() {
            n += 1;
            em += (e[k] - m[k]).powi(2);
            et += (e[k] - t[k]).powi(2);
            mt += (m[k] - t[k]).powi(2);
        }
    }
    let rms = |v: f64| (v / n as f64).sqrt();
    (n > 0).then(|| BeamCheck { samples: n, estimated_minus_measured: rms(em), estimated_rmse: rms(et), measured_rmse: rms(mt) })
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

/// A grid's scores against the seabed, over its covered cells (those with an elevation).
#[derive(Clone, Debug, PartialEq)]
pub struct Scores {
    pub cells: usize,
    pub covered: usize,
    /// Cells within the search radius of a sounding (what a radius fill would have claimed).
    pub reached: usize,
    pub rmse: f64,
    pub bias: f64,
    pub within_1_sigma: f64,
    pub within_2_sigma: f64,
    /// Mean stated uncertainty u_c and mean spread s_c over the covered cells (NaN spreads skipped).
    pub mean_uncertainty: f64,
    pub mean_spread: f64,
}

/// Score a result document's `grid` (read by [`estimator::grid::SeabedGrid::from_json`], the
/// service's reader) against the seabed.
pub fn score_grid(grid: &Value, seabed: &Seabed) -> anyhow::Result<Scores> {
    let g = estimator::grid::SeabedGrid::from_json(grid)?;
    let (mut covered, mut se, mut sum, mut w1, mut w2, mut su) = (0usize, 0.0, 0.0, 0usize, 0usize, 0.0);
    let (mut ss, mut ns) = (0.0, 0usize);
    for j in 0..g.ny {
        for i in 0..g.nx {
            let c = j * g.nx + i;
            let z = g.elevation[c];
            if !z.is_finite() {
                continue;
            }
            let (x, y) = g.centre(i, j);
            let e = z - seabed.height(x, y);
            covered += 1;
            se += e * e;
            sum += e;
            let u = g.uncertainty[c];
            su += u;
            w1 += usize::from(e.abs() <= u);
            w2 += usize::from(e.abs() <= 2.0 * u);
            if let Some(s) = g.spread.get(c).filter(|s| s.is_finite()) {
                ss += s;
                ns += 1;
            }
        }
    }
    if covered == 0 {
        bail!("the grid covers no cell");
    }
    let c = covered as f64;
    Ok(Scores {
        cells: g.nx * g.ny,
        covered,
        reached: g.reached,
        rmse: (se / c).sqrt(),
        bias: sum / c,
        within_1_sigma: w1 as f64 / c,
        within_2_sigma: w2 as f64 / c,
        mean_uncertainty: su / c,
        mean_spread: if ns > 0 { ss / ns as f64 } else { f64::NAN },
    })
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
    let mut depth_beam = None;
    for (set, job) in pending {
        let st = jobs::follow(&mut api, &job, o.quiet).await?;
        let results = api.results(&job).await?;
        let grid = results.get("grid").filter(|g| g.is_object()).with_context(|| format!("job {job} ({set}) made no grid: {}", results["grid_error"]))?;
        let sc = score_grid(grid, &sim.seabed)?;
        if depth_beam.is_none() {
            depth_beam = beam_check(&results);
        }
        let t = |k: &str| st.get(k).and_then(|v| v.as_str()).and_then(sdpgd_server::model::parse_rfc3339);
        let job_seconds = t("finished").zip(t("started")).map(|(b, a)| (b - a) as f64 / 1000.0);
        grids.push(GridScore {
            soundings: set.into(),
            job,
            cells: sc.cells,
            covered: sc.covered,
            coverage: sc.covered as f64 / sc.cells as f64,
            reached: sc.reached,
            rmse: sc.rmse,
            bias: sc.bias,
            within_1_sigma: sc.within_1_sigma,
            within_2_sigma: sc.within_2_sigma,
            mean_uncertainty: sc.mean_uncertainty,
            mean_spread: sc.mean_spread,
            job_seconds,
        });
    }
    Ok(SurveyReport { run: sim.run.name.clone(), duration_s: config.duration, extent, grids, depth_beam, wall_s: t0.elapsed().as_secs_f64() })
}

/// The report as a Markdown table.
pub fn markdown(r: &SurveyReport) -> String {
    let mut s = format!(
        "Run `{}` ({:.0} s simulated), grid extent x {:.1}…{:.1} m, y {:.1}…{:.1} m.\n\n| soundings | covered cells (a sounding inside) | coverage | reached (search radius) | RMSE (m) | bias (m) | within 1σ | within 2σ | mean σ̂ (m) | mean spread (m) | job (s) |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
        r.run, r.duration_s, r.extent[0], r.extent[1], r.extent[2], r.extent[3]
    );
    for g in &r.grids {
        s.push_str(&format!(
            "| {} | {} / {} | {:.1} % | {:.1} % | {:.3} | {:+.3} | {:.0} % | {:.0} % | {:.3} | {:.3} | {} |\n",
            g.soundings,
            g.covered,
            g.cells,
            100.0 * g.coverage,
            100.0 * g.reached as f64 / g.cells as f64,
            g.rmse,
            g.bias,
            100.0 * g.within_1_sigma,
            100.0 * g.within_2_sigma,
            g.mean_uncertainty,
            g.mean_spread,
            g.job_seconds.map(|t| format!("{t:.1}")).unwrap_or_else(|| "–".into())
        ));
    }
    let cover = |set: &str| r.grids.iter().find(|g| g.soundings == set).map(|g| g.covered as f64);
    if let (Some(a), Some(v)) = (cover("all"), cover("vertical")) {
        s.push_str(&format!("\nCoverage with every beam / the vertical beam alone: {:.2}× (issue 13 target ≥ 3×).\n", a / v.max(1.0)));
    }
    if let Some(b) = &r.depth_beam {
        s.push_str(&format!(
            "Depth beam over {} samples: SDP-GD − measured RMS {:.4} m; RMSE against the truth SDP-GD {:.4} m, measured {:.4} m.\n",
            b.samples, b.estimated_minus_measured, b.estimated_rmse, b.measured_rmse
        ));
    }
    s
}
