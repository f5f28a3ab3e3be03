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
    /// The scores, as members of this object (`cells`, `covered`, `coverage`, …).
    #[serde(flatten)]
    pub scores: Scores,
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
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Scores {
    pub cells: usize,
    pub covered: usize,
    /// covered / cells: cells with a sounding inside (the gridder fills no other).
    pub coverage: f64,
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
        coverage: covered as f64 / (g.nx * g.ny) as f64,
        reached: g.reached,
        rmse: (se / c).sqrt(),
        bias: sum / c,
        within_1_sigma: w1 as f64 / c,
        within_2_sigma: w2 as f64 / c,
        mean_uncertainty: su / c,
        mean_spread: if ns > 0 { ss / ns as f64 } else { f64::NAN },
    })
}

/// The lawnmower survey `o` describes, simulated: the simulation, its duration (s) and the grid
/// extent (the track's box padded by 3 m).
pub fn simulate_survey(o: &SurveyOptions) -> anyhow::Result<(crate::sim::Simulation, f64, [f64; 4])> {
    check(o)?;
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
    Ok((sim, config.duration, extent))
}

/// One sounding set's grid: its score and the job's results.
pub struct GriddedSet {
    pub score: GridScore,
    pub results: Value,
}

/// Grid the uploaded run `run_id` from each of `sets` through the service (one `sdpgd` job per
/// set, all submitted first) on `extent`, and score each grid against `seabed`.
pub async fn grid_sets(api: &mut Api, run_id: &str, sets: &[&str], o: &SurveyOptions, extent: [f64; 4], seabed: &Seabed) -> anyhow::Result<Vec<GriddedSet>> {
    let mut pending = Vec::new();
    for set in sets {
        let mut body = jobs::execute_body(run_id, None, &jobs::JobSpec { settings: Some(json!({"posterior": true})), ..Default::default() });
        body["grid"] = json!({"cell_size": o.cell_size, "extent": extent, "soundings": set});
        pending.push((*set, jobs::submit(api, "sdpgd", &body).await?));
    }
    let mut out = Vec::new();
    for (set, job) in pending {
        let st = jobs::follow(api, &job, o.quiet).await?;
        let results = api.results(&job).await?;
        let grid = results.get("grid").filter(|g| g.is_object()).with_context(|| format!("job {job} ({set}) made no grid: {}", results["grid_error"]))?;
        let scores = score_grid(grid, seabed)?;
        let t = |k: &str| st.get(k).and_then(|v| v.as_str()).and_then(sdpgd_server::model::parse_rfc3339);
        let job_seconds = t("finished").zip(t("started")).map(|(b, a)| (b - a) as f64 / 1000.0);
        let score = GridScore { soundings: set.into(), job, scores, job_seconds };
        out.push(GriddedSet { score, results });
    }
    Ok(out)
}

/// Simulate, grid each sounding set through the service, score.
pub async fn run_survey(o: &SurveyOptions) -> anyhow::Result<SurveyReport> {
    let t0 = Instant::now();
    let (sim, duration_s, extent) = simulate_survey(o)?;
    let mut api = Api::connect_with_token(&o.server, o.protocol, o.token.as_deref()).await?;
    let run_id = jobs::upload(&mut api, &sim.run).await?;
    let done = grid_sets(&mut api, &run_id, &SETS, o, extent, &sim.seabed).await?;
    let depth_beam = done.iter().find_map(|g| beam_check(&g.results));
    let grids = done.into_iter().map(|g| g.score).collect();
    Ok(SurveyReport { run: sim.run.name.clone(), duration_s, extent, grids, depth_beam, wall_s: t0.elapsed().as_secs_f64() })
}

/// The colour scales of the survey maps: elevation (NED z, m) of the truth and estimate maps,
/// and the ± metres of the difference map, which the uncertainty map (0 … metres) shares.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct MapScale {
    pub elevation_min: f64,
    pub elevation_max: f64,
    pub metres: f64,
}

/// The four maps of a grid against the truth, on the grid's cells (the same extent, `px` pixels
/// a cell; image x = NED x to the right, image y = NED y downwards, as `grid_sdpgd.png`):
/// `survey_truth.png` (z_true at each cell centre) and `survey_estimate.png` (ẑ) on one
/// elevation scale (shallow bright); `survey_difference.png` (ẑ − z_true, blue too shallow,
/// red too deep, ± `metres`) and `survey_uncertainty.png` (u, white 0 to dark red `metres`) on one
/// metre scale, `metres` the 98th percentile of max(|ẑ − z_true|, u) over the covered cells.
/// Empty cells are grey in the estimate maps.
pub fn write_maps(dir: &std::path::Path, grid: &Value, seabed: &Seabed, px: u32) -> anyhow::Result<(Vec<std::path::PathBuf>, MapScale)> {
    let g = estimator::grid::SeabedGrid::from_json(grid)?;
    let n = g.nx * g.ny;
    let truth: Vec<f64> = (0..n).map(|c| { let (x, y) = g.centre(c % g.nx, c / g.nx); seabed.height(x, y) }).collect();
    let diff: Vec<f64> = (0..n).map(|c| g.elevation[c] - truth[c]).collect();
    let (lo, hi) = truth.iter().chain(g.elevation.iter()).filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(*v), b.max(*v)));
    let mut big: Vec<f64> = (0..n).filter(|c| g.elevation[*c].is_finite()).map(|c| diff[c].abs().max(g.uncertainty[c])).collect();
    big.sort_by(f64::total_cmp);
    let metres = big.get((big.len() as f64 * 0.98) as usize).or(big.last()).copied().unwrap_or(1.0).max(1e-6);
    let scale = MapScale { elevation_min: lo, elevation_max: hi, metres };
    let span = (hi - lo).max(1e-9);
    let elevation = |v: f64| viridis((hi - v) / span);
    let maps: [(&str, &[f64], &dyn Fn(f64) -> [u8; 3]); 4] = [
        ("survey_truth.png", &truth, &elevation),
        ("survey_estimate.png", &g.elevation, &elevation),
        ("survey_difference.png", &diff, &|d: f64| diverging(d / metres)),
        ("survey_uncertainty.png", &g.uncertainty, &|u: f64| reds(u / metres)),
    ];
    let mut files = Vec::new();
    for (name, values, colour) in maps {
        let path = dir.join(name);
        cells_png(&path, g.nx, g.ny, values, colour, px).with_context(|| format!("writing {}", path.display()))?;
        files.push(path);
    }
    Ok((files, scale))
}

/// nx × ny cell values as a PNG of `px` pixels a cell (NaN grey).
fn cells_png(path: &std::path::Path, nx: usize, ny: usize, values: &[f64], colour: &dyn Fn(f64) -> [u8; 3], px: u32) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let px = px.clamp(1, 64);
    let root = BitMapBackend::new(path, ((nx as u32 * px).max(1), (ny as u32 * px).max(1))).into_drawing_area();
    root.fill(&RGBColor(200, 200, 200)).map_err(|e| anyhow::anyhow!("{e}"))?;
    for j in 0..ny {
        for i in 0..nx {
            let v = values[j * nx + i];
            if !v.is_finite() {
                continue;
            }
            let [r, g, b] = colour(v);
            let (x0, y0) = ((i as u32 * px) as i32, (j as u32 * px) as i32);
            root.draw(&Rectangle::new([(x0, y0), (x0 + px as i32, y0 + px as i32)], RGBColor(r, g, b).filled())).map_err(|e| anyhow::anyhow!("{e}"))?;
        }
    }
    root.present().map_err(|e| anyhow::anyhow!("{e}"))
}

fn lerp(stops: &[[f64; 3]], t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) * (stops.len() - 1) as f64;
    let i = (t.floor() as usize).min(stops.len() - 2);
    let w = t - i as f64;
    let c = |k: usize| (stops[i][k] + w * (stops[i + 1][k] - stops[i][k])).round() as u8;
    [c(0), c(1), c(2)]
}

/// t in [0, 1]: dark blue → yellow (the other seabed images' ramp).
fn viridis(t: f64) -> [u8; 3] {
    lerp(&[[68.0, 1.0, 84.0], [59.0, 82.0, 139.0], [33.0, 145.0, 140.0], [94.0, 201.0, 98.0], [253.0, 231.0, 37.0]], t)
}

/// t in [−1, 1]: blue (−1) → white (0) → red (+1).
fn diverging(t: f64) -> [u8; 3] {
    lerp(&[[33.0, 102.0, 172.0], [247.0, 247.0, 247.0], [178.0, 24.0, 43.0]], 0.5 * (t + 1.0))
}

/// t in [0, 1]: white → dark red.
fn reds(t: f64) -> [u8; 3] {
    lerp(&[[255.0, 255.0, 255.0], [252.0, 146.0, 114.0], [165.0, 15.0, 21.0]], t)
}

/// The report as a Markdown table.
pub fn markdown(r: &SurveyReport) -> String {
    let mut s = format!(
        "Run `{}` ({:.0} s simulated), grid extent x {:.1}…{:.1} m, y {:.1}…{:.1} m.\n\n| soundings | covered cells (a sounding inside) | coverage | reached (search radius) | RMSE (m) | bias (m) | within 1σ | within 2σ | mean σ̂ (m) | mean spread (m) | job (s) |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
        r.run, r.duration_s, r.extent[0], r.extent[1], r.extent[2], r.extent[3]
    );
    for g in &r.grids {
        let sc = &g.scores;
        s.push_str(&format!(
            "| {} | {} / {} | {:.1} % | {:.1} % | {:.3} | {:+.3} | {:.0} % | {:.0} % | {:.3} | {:.3} | {} |\n",
            g.soundings,
            sc.covered,
            sc.cells,
            100.0 * sc.coverage,
            100.0 * sc.reached as f64 / sc.cells as f64,
            sc.rmse,
            sc.bias,
            100.0 * sc.within_1_sigma,
            100.0 * sc.within_2_sigma,
            sc.mean_uncertainty,
            sc.mean_spread,
            g.job_seconds.map(|t| format!("{t:.1}")).unwrap_or_else(|| "–".into())
        ));
    }
    let cover = |set: &str| r.grids.iter().find(|g| g.soundings == set).map(|g| g.scores.covered as f64);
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

#[cfg(test)]
mod tests {
    use super::*;

    fn a_score() -> GridScore {
        let scores = Scores {
            cells: 40,
            covered: 10,
            coverage: 0.25,
            reached: 30,
            rmse: 0.5,
            bias: -0.1,
            within_1_sigma: 0.7,
            within_2_sigma: 0.9,
            mean_uncertainty: 0.4,
            mean_spread: f64::NAN,
        };
        GridScore { soundings: "all".into(), job: "j1".into(), scores, job_seconds: Some(2.5) }
    }

    #[test]
    fn a_grid_score_is_one_flat_object_in_the_report_order() {
        let text = serde_json::to_string(&a_score()).unwrap();
        let keys = [
            "soundings", "job", "cells", "covered", "coverage", "reached", "rmse", "bias", "within_1_sigma", "within_2_sigma", "mean_uncertainty", "mean_spread",
            "job_seconds",
        ];
        let at: Vec<usize> = keys.iter().map(|k| text.find(&format!("\"{k}\":")).unwrap_or_else(|| panic!("no `{k}` in {text}"))).collect();
        assert!(at.windows(2).all(|w| w[0] < w[1]), "keys out of order: {text}");
        let v: Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v.as_object().unwrap().len(), keys.len(), "{text}");
        assert_eq!((v["coverage"].as_f64(), v["reached"].as_u64(), v["mean_spread"].is_null()), (Some(0.25), Some(30), true));
    }

    #[test]
    fn the_markdown_row_reads_the_scores() {
        let r = SurveyReport { run: "r".into(), duration_s: 10.0, extent: [0.0, 1.0, 0.0, 1.0], grids: vec![a_score()], depth_beam: None, wall_s: 1.0 };
        let md = markdown(&r);
        assert!(md.contains("| all | 10 / 40 | 25.0 % | 75.0 % | 0.500 | -0.100 | 70 % | 90 % | 0.400 | NaN | 2.5 |"), "{md}");
    }
}
