//! `sdpgd demo`: a self-contained tour of the service.
//!
//! With no server given it starts one in-process (`sdpgd_server::serve` on random loopback
//! ports, SQLite store in a temporary folder), simulates two straight passes over the same seabed
//! (map from one, test on the other), submits an `sdpgd` job on the test pass with the
//! sonar-SLAM baseline for comparison, follows it live, scores both against the simulator's
//! ground truth and writes the table, plots and the seabed image into the output folder. Then
//! it flies a short lawnmower survey (3 lines × 30 m, 5 m apart), grids it through the service
//! from every beam and from the raw soundings, scores both against the true seabed and writes
//! the truth, estimate, difference and uncertainty maps on one extent and colour scale
//! (`survey_*.png`) with the figures (`survey.md`, `survey.json`; [`crate::survey`]).

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, anyhow};
use serde_json::{Value, json};

use crate::api::{Api, Protocol};
use crate::jobs::{self, JobSpec};
use crate::plot;
use crate::score::{self, MethodScores};
use crate::sim::{SimConfig, simulate};
use crate::sim::seabed::SeabedParams;
use crate::sim::sensors::SensorParams;

/// Demo options.
#[derive(Clone, Debug)]
pub struct DemoOptions {
    /// A running server (`http://host:port`; the gRPC address when `protocol` is gRPC); `None`
    /// starts an embedded one.
    pub server: Option<String>,
    pub protocol: Protocol,
    /// Output folder.
    pub out: PathBuf,
    /// Length of each pass, s.
    pub duration: f64,
    pub distortion: u8,
    /// Range noise σ, m.
    pub noise: f64,
    pub seed: u64,
    /// Resample the problem to this rate, Hz (the thesis' mode); `None`: the samples as
    /// recorded (the service's default).
    pub rate_hz: Option<f64>,
    /// No progress bar.
    pub quiet: bool,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions { server: None, protocol: Protocol::Rest, out: PathBuf::from("demo-out"), duration: 40.0, distortion: 4, noise: 0.1, seed: 1, rate_hz: None, quiet: false }
    }
}

/// What the demo produced.
#[derive(Debug)]
pub struct DemoOutcome {
    pub job: String,
    pub scores: Vec<MethodScores>,
    pub table: String,
    pub files: Vec<PathBuf>,
    /// Wall time of the job from submission to its end, s.
    pub job_seconds: f64,
    pub notes: Vec<String>,
}

/// An embedded server on loopback ports; stops when dropped or on [`EmbeddedServer::stop`].
pub struct EmbeddedServer {
    pub http_url: String,
    pub grpc_url: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
    _dir: tempfile::TempDir,
}

impl EmbeddedServer {
    /// Start `sdpgd_server::serve` with `Config::embedded` in a temporary folder.
    pub async fn start() -> anyhow::Result<EmbeddedServer> {
        EmbeddedServer::start_with(|_| {}).await
    }

    /// [`EmbeddedServer::start`] with the configuration adjusted by `tune` (e.g. an
    /// `auth_token`; readiness is checked on `/readyz`, which needs none).
    pub async fn start_with(tune: impl FnOnce(&mut sdpgd_server::Config)) -> anyhow::Result<EmbeddedServer> {
        let dir = tempfile::tempdir().context("creating a temporary folder for the embedded store")?;
        let mut config = sdpgd_server::Config::embedded(dir.path().to_path_buf());
        tune(&mut config);
        let http = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let grpc = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let http_url = format!("http://{}", http.local_addr()?);
        let grpc_url = format!("http://{}", grpc.local_addr()?);
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(sdpgd_server::serve(config, http, grpc, async move {
            let _ = rx.await;
        }));
        let server = EmbeddedServer { http_url, grpc_url, stop: Some(tx), task: Some(task), _dir: dir };
        let mut api = Api::connect(&server.http_url, Protocol::Rest).await?;
        let t0 = Instant::now();
        while !api.ready().await {
            if t0.elapsed() > Duration::from_secs(30) {
                return Err(anyhow!("the embedded server did not become ready within 30 s"));
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        Ok(server)
    }

    /// Stop the server and wait (at most 30 s) for it to finish.
    pub async fn stop(mut self) -> anyhow::Result<()> {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(task) = self.task.take() {
            match tokio::time::timeout(Duration::from_secs(30), task).await {
                Ok(Ok(r)) => r?,
                Ok(Err(e)) => return Err(anyhow!("the embedded server task failed: {e}")),
                Err(_) => return Err(anyhow!("the embedded server did not stop within 30 s")),
            }
        }
        Ok(())
    }
}

impl Drop for EmbeddedServer {
    fn drop(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
    }
}

/// The two passes of the demo: (map run, test run) over one seabed.
pub fn demo_runs(o: &DemoOptions) -> anyhow::Result<(crate::sim::Simulation, crate::sim::Simulation)> {
    let base = SimConfig {
        duration: o.duration,
        seabed: SeabedParams { distortion: o.distortion, seed: o.seed as u32, ..Default::default() },
        sensors: SensorParams { range_std: o.noise, ..Default::default() },
        ..Default::default()
    };
    let map = simulate(&SimConfig { seed: o.seed, name: Some(format!("demo-map-D{}-sigma{}", o.distortion, o.noise)), ..base.clone() })?;
    let test = simulate(&SimConfig { seed: o.seed + 1, name: Some(format!("demo-test-D{}-sigma{}", o.distortion, o.noise)), ..base })?;
    Ok((map, test))
}

/// Run the demo.
pub async fn run_demo(o: &DemoOptions) -> anyhow::Result<DemoOutcome> {
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    let embedded = match &o.server {
        Some(_) => None,
        None => Some(EmbeddedServer::start().await?),
    };
    let url = match (&o.server, &embedded) {
        (Some(u), _) => u.clone(),
        (None, Some(e)) => if o.protocol == Protocol::Grpc { e.grpc_url.clone() } else { e.http_url.clone() },
        _ => unreachable!(),
    };
    if let Some(e) = &embedded {
        eprintln!("embedded server: REST {} gRPC {}", e.http_url, e.grpc_url);
    }
    let result = demo_against(o, &url).await;
    if let Some(e) = embedded {
        let stopped = e.stop().await;
        match (&result, stopped) {
            (Err(_), Err(s)) => eprintln!("also: {s:#}"),
            (Ok(_), Err(s)) => return Err(s),
            _ => {}
        }
    }
    result
}

/// The demo against the server at `url`: simulate → run the job → score → write the files.
async fn demo_against(o: &DemoOptions, url: &str) -> anyhow::Result<DemoOutcome> {
    let (map, test) = demo_runs(o)?;
    eprintln!(
        "simulated two {:.0} s passes over seabed {} (range σ = {} m, SNR {} dB)",
        o.duration,
        test.run.seabed_id.as_deref().unwrap_or("?"),
        o.noise,
        test.report.snr_db.map(|s| format!("{s:.1}")).unwrap_or_else(|| "∞".into())
    );
    let mut api = Api::connect(url, o.protocol).await?;
    let (job, results, job_seconds) = run_job(&mut api, o, &map, &test).await?;
    let (scores, profiles) = score::score_results(&test.run, &results, 0)?;
    let table = score::table(&scores);
    let mut out = Outputs { dir: o.out.clone(), files: Vec::new(), notes: Vec::new() };
    out.write("results.json", serde_json::to_string(&results)?.as_bytes())?;
    let summary = json!({"job": job, "scored_against": "simulator ground truth", "scores": scores, "job_seconds": job_seconds});
    out.write("scores.json", serde_json::to_string_pretty(&summary)?.as_bytes())?;
    out.write("table.txt", table.as_bytes())?;
    out.write("profiles.csv", profiles_csv(&profiles).as_bytes())?;
    write_plots(&mut out, o, &profiles, &test)?;
    write_sdpgd_grid(&mut out, &results, &test, &profiles)?;
    match api.grid_png(&job).await {
        Ok(Some(png)) => out.write("grid.png", &png)?,
        Ok(None) => out.notes.push("the server made no seabed grid image (grid.png): seabed_truth.png is the simulator's ground truth".into()),
        Err(e) => out.notes.push(format!("could not fetch the seabed grid image (grid.png): {e:#}")),
    }
    if let Err(e) = survey_maps(&mut api, o, &mut out).await {
        out.notes.push(format!("the survey maps (survey_*.png, survey.md) failed: {e:#}"));
    }
    Ok(DemoOutcome { job, scores, table, files: out.files, job_seconds, notes: out.notes })
}

/// Upload the two passes and run the `sdpgd` job on the test pass (the map pass for the
/// sonar-SLAM baseline beside it, the service's grid of the reconstruction); follow it to the
/// end. The job id, its results and its wall time.
async fn run_job(api: &mut Api, o: &DemoOptions, map: &crate::sim::Simulation, test: &crate::sim::Simulation) -> anyhow::Result<(String, Value, f64)> {
    let map_id = jobs::upload(api, &map.run).await.context("uploading the map run")?;
    let test_id = jobs::upload(api, &test.run).await.context("uploading the test run")?;
    let spec = JobSpec { rate_hz: o.rate_hz, compare: vec!["sonar-slam".into()], ..Default::default() };
    let mut body = jobs::execute_body(&test_id, Some(&map_id), &spec);
    // The service grids the SDP-GD reconstruction (results `grid`, and `grid.png`).
    body["grid"] = json!({"cell_size": 0.5});
    let t0 = Instant::now();
    let job = jobs::submit(api, "sdpgd", &body).await.context("submitting the sdpgd job")?;
    eprintln!("job {job} submitted; following it");
    jobs::follow(api, &job, o.quiet).await?;
    let job_seconds = t0.elapsed().as_secs_f64();
    let results = api.results(&job).await?;
    Ok((job, results, job_seconds))
}

/// The demo's lawnmower survey (3 lines × 30 m, 5 m apart, the demo's distortion, noise and
/// seed), gridded by the service at 1 m from every beam (`all`: the SDP-GD depth beam and the
/// others' measured ranges) and from the raw soundings (`measured`), both scored against the true
/// seabed; the maps of the `all` grid and the figures.
async fn survey_maps(api: &mut Api, o: &DemoOptions, out: &mut Outputs) -> anyhow::Result<()> {
    use crate::survey::{self, SurveyOptions, SurveyReport};
    let t0 = Instant::now();
    let so = SurveyOptions { distortion: o.distortion, noise: o.noise, seed: o.seed, tracks: 3, track_length: 30.0, track_spacing: 5.0, cell_size: 1.0, quiet: o.quiet, ..Default::default() };
    let (sim, duration_s, extent) = survey::simulate_survey(&so)?;
    eprintln!("simulated a {duration_s:.0} s lawnmower survey ({} lines × {} m, {} m apart); gridding it", so.tracks, so.track_length, so.track_spacing);
    let run_id = jobs::upload(api, &sim.run).await.context("uploading the survey run")?;
    let done = survey::grid_sets(api, &run_id, &["all", "measured"], &so, extent, &sim.seabed).await?;
    let (files, scale) = survey::write_maps(&out.dir, &done[0].results["grid"], &sim.seabed, 8)?;
    out.files.extend(files);
    let report = SurveyReport {
        run: sim.run.name.clone(),
        duration_s,
        extent,
        grids: done.iter().map(|g| g.score.clone()).collect(),
        depth_beam: survey::beam_check(&done[0].results),
        wall_s: t0.elapsed().as_secs_f64(),
    };
    let text = format!(
        "# Demo survey: grids against the true seabed\n\n{}\nMaps of the `all` grid, 8 px per 1 m cell, image x = north, y = east (down): survey_truth.png and survey_estimate.png on one elevation scale, {:.2} … {:.2} m (NED z, down; shallow bright, deep dark); survey_difference.png (estimate − truth: blue too shallow, red too deep) ±{:.2} m and survey_uncertainty.png (white 0 to dark red) 0 … {:.2} m, one metre scale; grey: no sounding in the cell.\n",
        survey::markdown(&report),
        scale.elevation_min,
        scale.elevation_max,
        scale.metres,
        scale.metres
    );
    out.write("survey.md", text.as_bytes())?;
    out.write("survey.json", serde_json::to_string_pretty(&json!({"report": report, "map_scale": scale}))?.as_bytes())
}

/// The files the demo writes (in `dir`) and what it has to say about them.
struct Outputs {
    dir: PathBuf,
    files: Vec<PathBuf>,
    notes: Vec<String>,
}

impl Outputs {
    fn path(&mut self, name: &str) -> PathBuf {
        let p = self.dir.join(name);
        self.files.push(p.clone());
        p
    }

    fn write(&mut self, name: &str, bytes: &[u8]) -> anyhow::Result<()> {
        let p = self.path(name);
        std::fs::File::create(&p)?.write_all(bytes).with_context(|| format!("writing {}", p.display()))
    }

    /// A seabed grid as an image and as JSON.
    fn grid(&mut self, g: &estimator::grid::SeabedGrid) -> anyhow::Result<()> {
        let p = self.path("grid_sdpgd.png");
        plot::grid_png(&p, g, 8).map_err(|e| anyhow!("grid image: {e}"))?;
        self.write("grid_sdpgd.json", &serde_json::to_vec(g)?)
    }
}

/// The profiles as CSV: time, truth, the measurement, and x, y, range of every method.
fn profiles_csv(profiles: &score::Profiles) -> String {
    let mut csv = String::from("t,true_x,true_y,true_range,measured_range");
    for m in &profiles.methods {
        csv.push_str(&format!(",{0}_x,{0}_y,{0}_range", m.0.replace([' ', ',', '(', ')'], "_")));
    }
    csv.push('\n');
    let cell = |v: f64| if v.is_finite() { v.to_string() } else { String::new() };
    for k in 0..profiles.times.len() {
        csv.push_str(&format!("{},{},{},{},{}", profiles.times[k], cell(profiles.true_x[k]), cell(profiles.true_y[k]), cell(profiles.true_range[k]), cell(profiles.measured_range[k])));
        for m in &profiles.methods {
            csv.push_str(&format!(",{},{},{}", cell(m.1[k]), cell(m.2[k]), cell(m.3[k])));
        }
        csv.push('\n');
    }
    csv
}

/// The range profile, the track, and the true seabed with every method's track on it.
fn write_plots(out: &mut Outputs, o: &DemoOptions, profiles: &score::Profiles, test: &crate::sim::Simulation) -> anyhow::Result<()> {
    if !plot::font_available() {
        out.notes.push("no TTF font found (set SDPGD_FONT): plots are drawn without text".into());
    }
    let title = format!("seabed range, distortion {}, σ = {} m", o.distortion, o.noise);
    let p = out.path("profile.png");
    plot::profile_png(&p, profiles, &title).map_err(|e| anyhow!("profile plot: {e}"))?;
    let p = out.path("track.png");
    plot::track_png(&p, profiles, "track: truth (black) and estimates").map_err(|e| anyhow!("track plot: {e}"))?;
    let finite_track = |x: &[f64], y: &[f64]| -> Vec<(f64, f64)> { x.iter().zip(y).filter(|(a, b)| a.is_finite() && b.is_finite()).map(|(a, b)| (*a, *b)).collect() };
    let mut tracks = vec![finite_track(&profiles.true_x, &profiles.true_y)];
    tracks.extend(profiles.methods.iter().map(|m| finite_track(&m.1, &m.2)));
    let p = out.path("seabed_truth.png");
    plot::seabed_png(&p, &test.seabed, &tracks, 900).map_err(|e| anyhow!("seabed image: {e}"))
}

/// The service's grid of the SDP-GD reconstruction when the results have one; else a
/// client-side grid (estimator::grid, Gaussian-weighted mean): seabed z = vehicle depth (depth
/// sensor, interpolated) + reconstructed range.
fn write_sdpgd_grid(out: &mut Outputs, results: &Value, test: &crate::sim::Simulation, profiles: &score::Profiles) -> anyhow::Result<()> {
    let why = match server_grid(results) {
        Ok(Some(g)) => return out.grid(&g),
        Ok(None) => results.get("grid_error").and_then(|e| e.as_str()).map(|e| format!(" ({e})")).unwrap_or_default(),
        Err(e) => format!(" that reads ({e})"),
    };
    let (Some(depth), Some(m)) = (test.run.depth.as_ref(), profiles.methods.first()) else { return Ok(()) };
    out.notes.push(format!("the results have no seabed grid{why}: grid_sdpgd.png is gridded client-side"));
    let soundings: Vec<estimator::grid::Sounding> = (0..profiles.times.len())
        .map(|k| estimator::grid::Sounding { x: m.1[k], y: m.2[k], z: score::interpolate(depth, 0, profiles.times[k]) + m.3[k], sigma: 0.0 })
        .collect();
    let spec = estimator::grid::GridSpec { cell_size: 0.5, extent: None, gaussian_width: Some(0.75), search_radius: Some(2.0) };
    match estimator::grid::grid(&soundings, &spec) {
        Ok(g) => out.grid(&g),
        Err(e) => {
            out.notes.push(format!("could not grid the reconstruction: {e}"));
            Ok(())
        }
    }
}

/// Convenience for callers that print: the outcome as JSON.
pub fn outcome_json(o: &DemoOutcome) -> Value {
    json!({"job": o.job, "scores": o.scores, "files": o.files, "job_seconds": o.job_seconds, "notes": o.notes})
}

/// The service's seabed grid from a result document (`results.grid`; JSON null = empty cell):
/// `None` when the results have none, an error when it does not read
/// ([`estimator::grid::SeabedGrid::from_json`], the service's own reader).
pub fn server_grid(results: &Value) -> Result<Option<estimator::grid::SeabedGrid>, estimator::grid::GridError> {
    match results.get("grid").filter(|g| g.is_object()) {
        Some(g) => estimator::grid::SeabedGrid::from_json(g).map(Some),
        None => Ok(None),
    }
}
