//! `sdpgd`: the simulator client of the sdpgd service.
//!
//! ```text
//! sdpgd simulate --mission straight --distortion 4 --noise 0.1 --current 0.2 --seed 1 --duration 55 -o run.json [--csv DIR]
//! sdpgd submit run.json --server http://127.0.0.1:8080 [--grpc] [--model-from chirp.json [--model-structure black-box]]
//! sdpgd watch JOB --server URL [--grpc]
//! sdpgd demo [--server URL] [--out demo-out]
//! sdpgd validate [--bags DIR] [--manifest FILE] [--out DIR] [--noise 0,0.1] [--seabeds D0] [--limit N] [--report docs/validation.md] [--sysid]
//! sdpgd seabed-stats [--recordings ../shared/data/thesis-runs/] [--seeds 8] [--report docs/validation.md] [--check]
//! sdpgd load --server URL [--grpc] [--token T] --concurrency 8 --jobs 64
//! ```
//!
//! `submit`, `watch`, `load`, `accuracy --server` and `validate --server` send `--token` (or
//! `SDPGD_AUTH_TOKEN`) as a bearer token when the server requires one.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use sdpgd_client::sim::current::CurrentParams;
use sdpgd_client::sim::mission::Mission;
use sdpgd_client::sim::{SimConfig, simulate, write_csv};
use sdpgd_client::api::{Api, Protocol};
use sdpgd_client::demo::{DemoOptions, run_demo};
use sdpgd_client::{jobs, jobs::JobSpec, score};
use sdpgd_server::runs::{InputKind, Run};

#[derive(Parser)]
#[command(name = "sdpgd", version, about = "Simulate vehicle runs, send them to an sdpgd server, follow the jobs")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum MissionKind {
    Straight,
    Lawnmower,
    Chirp,
    Station,
}

#[derive(Clone, Copy, ValueEnum)]
enum InputVariant {
    /// Velocity commands (the thesis' reference input).
    Reference,
    /// Thruster commands (the thesis' control input).
    Control,
}

#[derive(clap::Args)]
struct SimulateArgs {
    /// Mission to fly.
    #[arg(long, value_enum, default_value = "straight")]
    mission: MissionKind,
    /// Seabed distortion level 0 (flat) ..= 12 (chaotic).
    #[arg(long, default_value_t = 4)]
    distortion: u8,
    /// Range noise σ, m (thesis: 0.01, 0.1, 0.5, 1.0).
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Mean water current speed, m/s (thesis: 0.2 to 1.2).
    #[arg(long, default_value_t = 0.0)]
    current: f64,
    /// The current flows against the motion (−x) instead of with it (+x).
    #[arg(long)]
    against: bool,
    /// Run seed (noise, current, dropouts, SLAM drift).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seabed seed (default: the run seed).
    #[arg(long)]
    seabed_seed: Option<u32>,
    /// Simulated time, s.
    #[arg(long, default_value_t = 55.0)]
    duration: f64,
    /// Which input the run records.
    #[arg(long, value_enum, default_value = "reference")]
    input: InputVariant,
    /// Visual-SLAM turbidity 0 (clear) ..= 1 (murky).
    #[arg(long)]
    turbidity: Option<f64>,
    /// Switch the depth-hold loop off (the chirp mission then sweeps the heave command too,
    /// exciting every velocity channel for identification).
    #[arg(long)]
    no_depth_hold: bool,
    /// A full simulator configuration (JSON, `SimConfig`); the other options override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output run file (JSON).
    #[arg(short, long)]
    output: PathBuf,
    /// Also write every stream as CSV into this folder.
    #[arg(long)]
    csv: Option<PathBuf>,
}

#[derive(clap::Args)]
struct ServerArgs {
    /// Server URL (`http://host:port`: the REST address, or the gRPC address with `--grpc`).
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    server: String,
    /// Use gRPC instead of REST.
    #[arg(long)]
    grpc: bool,
    /// Bearer token, when the server requires one (its `SDPGD_AUTH_TOKEN`).
    #[arg(long, env = "SDPGD_AUTH_TOKEN", hide_env_values = true)]
    token: Option<String>,
}

impl ServerArgs {
    /// With `embedded`, an in-process server (kept alive by the returned handle) and its
    /// address for the chosen protocol; otherwise `--server` as given.
    async fn start_or_connect(&self, embedded: bool) -> anyhow::Result<(Option<sdpgd_client::demo::EmbeddedServer>, String)> {
        if !embedded {
            return Ok((None, self.server.clone()));
        }
        let e = sdpgd_client::demo::EmbeddedServer::start().await?;
        let url = if self.grpc { e.grpc_url.clone() } else { e.http_url.clone() };
        Ok((Some(e), url))
    }

    fn protocol(&self) -> Protocol {
        if self.grpc { Protocol::Grpc } else { Protocol::Rest }
    }
    async fn connect(&self) -> anyhow::Result<Api> {
        Api::connect_with_token(&self.server, self.protocol(), self.token.as_deref()).await
    }
}

#[derive(clap::Args)]
struct SubmitArgs {
    /// The run to submit (JSON, as written by `sdpgd simulate`).
    run: PathBuf,
    #[command(flatten)]
    server: ServerArgs,
    /// A second run over the same seabed to map from (enables `--compare sonar-slam`).
    #[arg(long)]
    map_run: Option<PathBuf>,
    /// Output rows.
    #[arg(long, value_delimiter = ',', default_value = "x,y,depth")]
    rows: Vec<String>,
    /// Input variant.
    #[arg(long, value_enum, default_value = "reference")]
    input: InputVariant,
    /// Uniform problem sample rate, Hz (the thesis' mode; default: the samples as recorded).
    #[arg(long)]
    rate_hz: Option<f64>,
    /// Methods to compare with (e.g. `sonar-slam`, `smoother`).
    #[arg(long, value_delimiter = ',')]
    compare: Vec<String>,
    /// Solver settings (JSON file, `estimator::SolveSettings`).
    #[arg(long)]
    settings: Option<PathBuf>,
    /// Identify the vehicle model from this run (e.g. `sdpgd simulate --mission chirp`), store it
    /// with the submitted run (`PUT /runs/{id}/model`) and solve with it.
    #[arg(long)]
    model_from: Option<PathBuf>,
    /// Model structure for `--model-from`.
    #[arg(long, value_enum, default_value = "grey-box")]
    model_structure: ModelStructureArg,
    /// Solve only the first N steps.
    #[arg(long)]
    max_steps: Option<usize>,
    /// Write the results document here.
    #[arg(short, long)]
    output: Option<PathBuf>,
    /// Submit and print the job id without following it.
    #[arg(long)]
    detach: bool,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// `--model-structure`.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum ModelStructureArg {
    /// Positions integrate velocities; 3×3 velocity dynamics and input blocks (18 parameters).
    GreyBox,
    /// The full 6-state model with its position output map (72 parameters).
    BlackBox,
}

#[derive(clap::Args)]
struct WatchArgs {
    /// Job id.
    job: String,
    #[command(flatten)]
    server: ServerArgs,
    /// Resume after this event sequence number.
    #[arg(long, default_value_t = 0)]
    from: u64,
    /// Print every event as a JSON line instead of a progress bar.
    #[arg(long)]
    events: bool,
}

#[derive(clap::Args)]
struct SeabedStatsArgs {
    /// Folder of recordings (`.bag` / `.mcap`) to compare with.
    #[arg(long, default_value = "../shared/data/thesis-runs/")]
    recordings: PathBuf,
    /// Manifest (columns `file`, `seabed`); default `RECORDINGS/manifest.csv` when it exists,
    /// else the seabed label from the file names.
    #[arg(long)]
    manifest: Option<PathBuf>,
    /// Simulated straight runs per level (seeds 1..=N).
    #[arg(long, default_value_t = 8)]
    seeds: u64,
    /// Write the table and the per-run statistics into the `seabeds` section of this file.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Exit with an error when a level is out of tolerance.
    #[arg(long)]
    check: bool,
    /// Seabed parameters other than the defaults, as JSON (`SeabedParams` fields, e.g.
    /// `{"relief": 1.5}`); `distortion` and `seed` are set per level and run.
    #[arg(long)]
    seabed: Option<String>,
}

#[derive(clap::Args)]
struct DemoArgs {
    /// Use this server instead of starting an embedded one.
    #[arg(long)]
    server: Option<String>,
    /// Use gRPC (with `--server`: its gRPC address).
    #[arg(long)]
    grpc: bool,
    /// Output folder.
    #[arg(long, default_value = "demo-out")]
    out: PathBuf,
    /// Length of each pass, s.
    #[arg(long, default_value_t = 40.0)]
    duration: f64,
    /// Seabed distortion level.
    #[arg(long, default_value_t = 4)]
    distortion: u8,
    /// Range noise σ, m.
    #[arg(long, default_value_t = 0.1)]
    noise: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Resample the problem to this rate, Hz (the thesis' mode); default: the samples as
    /// recorded, as the service does.
    #[arg(long)]
    rate_hz: Option<f64>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct LoadArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Closed loop: workers; open loop: the in-flight limit.
    #[arg(long, default_value_t = 2)]
    concurrency: usize,
    /// Total jobs.
    #[arg(long, default_value_t = 10)]
    jobs: usize,
    /// Stop submitting after this many seconds.
    #[arg(long, default_value_t = 300.0)]
    duration: f64,
    /// Open loop at this many jobs per second (default: closed loop).
    #[arg(long)]
    rate: Option<f64>,
    /// Run lengths of the mix, s.
    #[arg(long, value_delimiter = ',', default_value = "55")]
    mix: Vec<f64>,
    /// Processes of the mix (`sdpgd`, `smoother`, `sonar-slam`, `sonar-slam-prefiltered`).
    #[arg(long = "process", value_delimiter = ',', default_value = "sdpgd")]
    processes: Vec<String>,
    /// Problem sample rate, Hz.
    #[arg(long, default_value_t = 2.0)]
    rate_hz: f64,
    /// Solve only the first N samples of each run (100 = the thesis-size job; 0 = the whole run).
    #[arg(long, default_value_t = 100)]
    steps: usize,
    /// Write the JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Start an embedded server on loopback and load it instead of `--server`.
    #[arg(long)]
    embedded: bool,
    #[arg(long)]
    quiet: bool,
}

#[derive(clap::Args)]
struct AccuracyArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Start an embedded server on loopback instead of using `--server`.
    #[arg(long)]
    embedded: bool,
    /// Distortion levels (default: the thesis' 0,1,2,3,4,6,7,8,10,12).
    #[arg(long, value_delimiter = ',')]
    distortions: Vec<u8>,
    /// Noise levels σ, m (default: the thesis' 0,0.01,0.1,0.5,1.0).
    #[arg(long, value_delimiter = ',')]
    noises: Vec<f64>,
    /// Input variants.
    #[arg(long, value_delimiter = ',', default_value = "reference,control")]
    inputs: Vec<String>,
    /// Pass length, s.
    #[arg(long, default_value_t = 55.0)]
    duration: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Uniform problem sample rate, Hz (the thesis' mode; default: the samples as recorded).
    #[arg(long)]
    rate_hz: Option<f64>,
    /// Output folder.
    #[arg(long, default_value = "accuracy-out")]
    out: PathBuf,
    /// Baselines compared in every job (default: `sonar-slam` and `sonar-slam-prefiltered`).
    #[arg(long, value_delimiter = ',')]
    baselines: Vec<String>,
    /// Also write the Markdown report into section `accuracy` of this file (e.g. `docs/validation.md`).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Published values to show beside ours (CSV: input,noise,distortion,method,rmse_x,rmse_y,rmse_depth,r2_depth).
    #[arg(long)]
    published: Option<PathBuf>,
    #[arg(long)]
    quiet: bool,
}

/// `sdpgd import FILE -o RUN.json [--set key=value ...] [--tum TRAJ.txt --tum-frame enu]`
#[derive(clap::Args)]
struct ImportArgs {
    /// The recording (ROS1 bag, or ROS2 MCAP).
    file: PathBuf,
    /// Where to write the run (JSON).
    #[arg(short, long)]
    output: PathBuf,
    /// The vehicle profile: a TOML or JSON file (docs/vehicle-profiles.md) or a built-in
    /// profile's name (default `desistek_saga`): which topic plays which role and how each
    /// sensor is mounted. Applied before `--set`.
    #[arg(long, value_name = "FILE|NAME")]
    profile: Option<String>,
    /// Import option overrides, as the service's `POST /runs/import` query takes them
    /// (e.g. `--set dvl=/rov/dvl --set frame=enu --set name=pass1 --set optional=current`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// A TUM trajectory (`timestamp tx ty tz qx qy qz qw`, e.g. from visual SLAM) to store as
    /// the run's `positions` (the visual-SLAM variant's measurement); needs `--tum-frame`.
    #[arg(long, requires = "tum_frame")]
    tum: Option<PathBuf>,
    /// World convention of the TUM positions (after `--tum-align`): `ned` or `enu`. Required
    /// with `--tum`: a SLAM map frame cannot be told from the file.
    #[arg(long, value_enum)]
    tum_frame: Option<TumFrameArg>,
    /// The TUM timestamps' clock: `bag` (the recording's time: the import's start time is
    /// subtracted) or `run` (already seconds on the run's clock).
    #[arg(long, value_enum, default_value = "bag")]
    tum_clock: TumClock,
    /// A rigid alignment applied to the TUM positions first (JSON file
    /// `{"rotation": [[..],[..],[..]], "translation": [x, y, z]}`).
    #[arg(long)]
    tum_align: Option<PathBuf>,
}

#[derive(Clone, Copy, ValueEnum)]
enum TumFrameArg {
    Ned,
    Enu,
}

#[derive(Clone, Copy, ValueEnum)]
enum TumClock {
    Bag,
    Run,
}

/// `sdpgd validate [--bags DIR] [--manifest FILE] [--out DIR] [--report docs/validation.md] [--sysid]`
#[derive(clap::Args)]
struct ValidateArgs {
    /// Folder of recordings (ROS1 bags / MCAP files).
    #[arg(long, default_value = "../shared/data/thesis-runs/")]
    bags: PathBuf,
    /// Manifest (CSV with columns `file`, `seabed`[, `current`]); default `BAGS/manifest.csv`,
    /// without it the seabed is the last `D<n>` token of each file name.
    #[arg(long)]
    manifest: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "validate-out")]
    out: PathBuf,
    /// Use this server instead of starting an embedded one.
    #[arg(long)]
    server: Option<String>,
    /// Use gRPC (with `--server`: its gRPC address).
    #[arg(long)]
    grpc: bool,
    /// Bearer token of `--server`, when it requires one (its `SDPGD_AUTH_TOKEN`).
    #[arg(long, env = "SDPGD_AUTH_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// Range noise levels σ, m (default: the thesis' 0,0.01,0.1,0.5,1.0).
    #[arg(long, value_delimiter = ',')]
    noise: Vec<f64>,
    /// Only these seabeds (as the manifest names them).
    #[arg(long, value_delimiter = ',')]
    seabeds: Vec<String>,
    /// At most this many (map, test) pairs.
    #[arg(long)]
    limit: Option<usize>,
    /// Noise seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Input variant.
    #[arg(long, value_enum, default_value = "reference")]
    input: InputVariant,
    /// Uniform problem sample rate, Hz (the thesis' mode; default: the samples as recorded).
    #[arg(long)]
    rate_hz: Option<f64>,
    /// Write the summary into the `recorded` section of this file (e.g. docs/validation.md).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Also identify grey-box and black-box models (chirp runs and the recorded runs) and write
    /// the report (`sysid.md`, and the `sysid` section of `--report`).
    #[arg(long)]
    sysid: bool,
    #[arg(long)]
    quiet: bool,
}

#[derive(Subcommand)]
enum Command {
    /// SDP-GD and the sonar-SLAM baselines on recorded runs (pairs over the same seabed, range
    /// noise sweep), scored against ground truth; tables, plots, `docs/validation.md`.
    Validate(ValidateArgs),
    /// The thesis' accuracy grid (distortion × noise × input) through a server.
    Accuracy(AccuracyArgs),
    /// Drive a server with jobs and report throughput and latency percentiles.
    Load(LoadArgs),
    /// Simulate a run and write it as JSON (and CSV).
    Simulate(SimulateArgs),
    /// Import a recording (ROS1 bag or MCAP) as a run the service accepts.
    Import(ImportArgs),
    /// Create a run on a server, submit an `sdpgd` job on it and follow it live.
    Submit(SubmitArgs),
    /// Follow a job's events (SSE or WatchJob) until it ends.
    Watch(WatchArgs),
    /// Start an embedded server (unless `--server`), simulate a survey, submit it, follow it,
    /// print the accuracy table and write plots into `./demo-out`.
    Demo(DemoArgs),
    /// Along-track relief statistics (relief std, γ-ratios) of the simulator's seabeds against
    /// a folder of recordings, per distortion level.
    SeabedStats(SeabedStatsArgs),
    /// A simulated lawnmower survey gridded from each sounding set (all beams, SDP-GD beam,
    /// raw beams, vertical), each grid scored against the true seabed: coverage, RMSE, bias,
    /// calibration.
    Survey(SurveyArgs),
}

#[derive(clap::Args)]
struct SurveyArgs {
    #[command(flatten)]
    server: ServerArgs,
    /// Start an embedded server on loopback instead of using `--server`.
    #[arg(long)]
    embedded: bool,
    #[arg(long, default_value_t = 4)]
    distortion: u8,
    /// Range noise σ, m.
    #[arg(long, default_value_t = 0.1)]
    noise: f64,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value_t = 4)]
    tracks: usize,
    /// Track length, m.
    #[arg(long, default_value_t = 40.0)]
    track_length: f64,
    /// Distance between tracks, m.
    #[arg(long, default_value_t = 5.0)]
    track_spacing: f64,
    /// Grid cell size, m.
    #[arg(long, default_value_t = 1.0)]
    cell_size: f64,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    #[arg(long)]
    quiet: bool,
}

async fn cmd_survey(a: &SurveyArgs) -> anyhow::Result<()> {
    use sdpgd_client::survey::{SurveyOptions, markdown, run_survey};
    let (embedded, server) = a.server.start_or_connect(a.embedded).await?;
    let o = SurveyOptions {
        server,
        protocol: a.server.protocol(),
        token: if a.embedded { None } else { a.server.token.clone() },
        distortion: a.distortion,
        noise: a.noise,
        seed: a.seed,
        tracks: a.tracks,
        track_length: a.track_length,
        track_spacing: a.track_spacing,
        cell_size: a.cell_size,
        quiet: a.quiet,
    };
    let r = run_survey(&o).await;
    if let Some(e) = embedded {
        e.stop().await?;
    }
    let r = r?;
    print!("{}", markdown(&r));
    println!("\n{} grids in {:.1} s", r.grids.len(), r.wall_s);
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_vec_pretty(&r)?).map_err(|e| anyhow::anyhow!("writing {}: {e}", p.display()))?;
    }
    Ok(())
}

fn read_run(path: &PathBuf) -> anyhow::Result<Run> {
    let bytes = std::fs::read(path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
    let run: Run = serde_json::from_slice(&bytes).map_err(|e| anyhow::anyhow!("{}: not a run: {e}", path.display()))?;
    run.validate().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(run)
}

async fn cmd_submit(a: &SubmitArgs) -> anyhow::Result<()> {
    let run = read_run(&a.run)?;
    let map = a.map_run.as_ref().map(read_run).transpose()?;
    let settings = match &a.settings {
        Some(p) => Some(serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(p)?).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?),
        None => None,
    };
    let mut api = a.server.connect().await?;
    let run_id = jobs::upload(&mut api, &run).await?;
    eprintln!("run {} created as {run_id}", run.name);
    let map_id = match &map {
        Some(m) => {
            let id = jobs::upload(&mut api, m).await?;
            eprintln!("map run {} created as {id}", m.name);
            Some(id)
        }
        None => None,
    };
    if let Some(p) = &a.model_from {
        let source = read_run(p)?;
        let source_id = jobs::upload(&mut api, &source).await?;
        let structure = match a.model_structure {
            ModelStructureArg::GreyBox => "grey_box",
            ModelStructureArg::BlackBox => "black_box",
        };
        let input = match a.input {
            InputVariant::Reference => "reference",
            InputVariant::Control => "control",
        };
        let req = serde_json::json!({"identify": {"from_run": source_id, "structure": structure, "rate_hz": a.rate_hz.unwrap_or(2.0), "input": input}});
        let m = api.set_run_model(&run_id, &req).await?;
        let fit = |k: &str| m["identification"][k]["fit_percent"].as_array().map(|v| v.iter().map(|f| format!("{:.1}", f.as_f64().unwrap_or(f64::NAN))).collect::<Vec<_>>().join(" "));
        eprintln!(
            "model identified from {} ({structure}, {} parameters, stable: {}), stored with run {run_id}; fit % [x y z vx vy vz] identification [{}] validation [{}]",
            source.name,
            m["identification"]["parameters"],
            m["identification"]["stable"],
            fit("identification").unwrap_or_default(),
            fit("validation").unwrap_or_default()
        );
    }
    let spec = JobSpec {
        rows: a.rows.clone(),
        input: match a.input {
            InputVariant::Reference => "reference".into(),
            InputVariant::Control => "control".into(),
        },
        rate_hz: a.rate_hz,
        compare: a.compare.clone(),
        settings,
        horizon: a.max_steps.map(|n| serde_json::json!({"mode": "truncate", "max_steps": n})),
    };
    let body = jobs::execute_body(&run_id, map_id.as_deref(), &spec);
    let job = jobs::submit(&mut api, "sdpgd", &body).await?;
    println!("{job}");
    if a.detach {
        return Ok(());
    }
    jobs::follow(&mut api, &job, a.quiet).await?;
    let results = api.results(&job).await?;
    if let Some(p) = &a.output {
        std::fs::write(p, serde_json::to_vec(&results)?)?;
        eprintln!("results written to {}", p.display());
    }
    if run.ground_truth.is_some() {
        match score::score_results(&run, &results, 0) {
            Ok((scores, _)) => print!("{}", score::table(&scores)),
            Err(e) => eprintln!("could not score against ground truth: {e:#}"),
        }
    }
    Ok(())
}

async fn cmd_watch(a: &WatchArgs) -> anyhow::Result<()> {
    let mut api = a.server.connect().await?;
    if a.events {
        api.watch(&a.job, a.from, |ev| println!("{}", serde_json::to_string(ev).unwrap_or_default())).await?;
        let st = api.job(&a.job).await?;
        eprintln!("job {} {}", a.job, st.get("status").and_then(|s| s.as_str()).unwrap_or("?"));
        return Ok(());
    }
    let st = jobs::follow(&mut api, &a.job, false).await?;
    println!("{}", serde_json::to_string_pretty(&st)?);
    Ok(())
}

async fn cmd_load(a: &LoadArgs) -> anyhow::Result<()> {
    let (embedded, server) = a.server.start_or_connect(a.embedded).await?;
    let o = sdpgd_client::load::LoadOptions {
        server,
        protocol: a.server.protocol(),
        concurrency: a.concurrency,
        jobs: a.jobs,
        duration_s: a.duration,
        rate: a.rate,
        run_lengths: a.mix.clone(),
        processes: a.processes.clone(),
        rate_hz: a.rate_hz,
        max_steps: (a.steps > 0).then_some(a.steps),
        quiet: a.quiet,
        token: a.server.token.clone(),
    };
    let r = sdpgd_client::load::run_load(&o).await;
    if let Some(e) = embedded {
        e.stop().await?;
    }
    let r = r?;
    let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "—".into());
    println!("{} {} concurrency {}: {} submitted, {} succeeded in {:.1} s ({:.3} jobs/s)", r.protocol, r.mode, r.concurrency, r.submitted, r.succeeded, r.wall_s, r.throughput_per_s);
    for (name, p) in [("submit", &r.submit_latency_s), ("completion", &r.completion_latency_s)] {
        println!("  {name:<10} p50 {} p90 {} p99 {} max {} s (n = {})", f(p.p50), f(p.p90), f(p.p99), f(p.max), p.n);
    }
    if r.completion_by_kind.len() > 1 {
        for (kind, p) in &r.completion_by_kind {
            println!("  {kind:<24} completion p50 {} p90 {} max {} s (n = {})", f(p.p50), f(p.p90), f(p.max), p.n);
        }
    }
    let peak = r.queue_depth.iter().map(|x| x.1).max();
    println!("  queue depth: peak {} over {} samples (once a second; full series in the JSON report)", peak.map(|p| p.to_string()).unwrap_or_else(|| "—".into()), r.queue_depth.len());
    if !r.errors.is_empty() {
        println!("  errors: {:?}", r.errors);
    }
    if let Some(p) = &a.report {
        std::fs::write(p, serde_json::to_vec_pretty(&r)?)?;
        eprintln!("report written to {}", p.display());
    }
    Ok(())
}

async fn cmd_accuracy(a: &AccuracyArgs) -> anyhow::Result<()> {
    use sdpgd_client::accuracy::{self, AccuracyOptions, ReportMeta, THESIS_DISTORTIONS, THESIS_NOISES, run_accuracy_timed, tables};
    let (embedded, server) = a.server.start_or_connect(a.embedded).await?;
    let o = AccuracyOptions {
        server: server.clone(),
        protocol: a.server.protocol(),
        token: if a.embedded { None } else { a.server.token.clone() },
        distortions: if a.distortions.is_empty() { THESIS_DISTORTIONS.to_vec() } else { a.distortions.clone() },
        noises: if a.noises.is_empty() { THESIS_NOISES.to_vec() } else { a.noises.clone() },
        inputs: a.inputs.clone(),
        duration: a.duration,
        seed: a.seed,
        rate_hz: a.rate_hz,
        out: a.out.clone(),
        quiet: a.quiet,
        baselines: if a.baselines.is_empty() { accuracy::default_baselines() } else { a.baselines.clone() },
    };
    let r = run_accuracy_timed(&o).await;
    if let Some(e) = embedded {
        e.stop().await?;
    }
    let (mut cases, timing) = r?;
    if let Some(p) = &a.published {
        let n = accuracy::merge_published(&mut cases, p)?;
        eprintln!("{n} published rows from {}", p.display());
    }
    print!("{}", tables(&cases));
    println!("\ngrid of {} cases in {:.1} s; written to {}", cases.len(), timing.wall_s, o.out.display());
    if let Some(path) = &a.report {
        let args: Vec<String> = std::env::args().skip(1).map(|x| if x.contains(' ') { format!("'{x}'") } else { x }).collect();
        let build = if cfg!(debug_assertions) { "debug build" } else { "release build" };
        let proto = match o.protocol {
            Protocol::Rest => "REST",
            Protocol::Grpc => "gRPC",
        };
        let meta = ReportMeta {
            command: format!("sdpgd {}", args.join(" ")),
            machine: match std::fs::read_to_string("/proc/loadavg").ok().and_then(|l| l.split_whitespace().next().map(str::to_string)) {
                Some(l) => format!("{}, load average {l} at the end", accuracy::machine_description()),
                None => accuracy::machine_description(),
            },
            date: sdpgd_server::model::rfc3339(sdpgd_server::model::now_ms()),
            server: if a.embedded { format!("embedded in the client process (embedded store, {} {build})", proto) } else { format!("{server} over {}, client {build}", proto) },
            timing,
        };
        accuracy::write_report(path, &accuracy::report_markdown(&cases, &o, &meta))?;
        println!("report: section `accuracy` of {}", path.display());
    }
    Ok(())
}

async fn cmd_validate(a: &ValidateArgs) -> anyhow::Result<()> {
    use sdpgd_client::validate::{THESIS_NOISES, ValidateOptions, run_validate, summary, summary_markdown};
    let o = ValidateOptions {
        bags: a.bags.clone(),
        manifest: a.manifest.clone(),
        out: a.out.clone(),
        server: a.server.clone(),
        protocol: if a.grpc { Protocol::Grpc } else { Protocol::Rest },
        token: if a.server.is_some() { a.token.clone() } else { None },
        noises: if a.noise.is_empty() { THESIS_NOISES.to_vec() } else { a.noise.clone() },
        seabeds: a.seabeds.clone(),
        limit: a.limit,
        seed: a.seed,
        input: match a.input {
            InputVariant::Reference => "reference".into(),
            InputVariant::Control => "control".into(),
        },
        rate_hz: a.rate_hz,
        window: 4,
        report: a.report.clone(),
        sysid: a.sysid,
        command: std::iter::once("sdpgd".to_string()).chain(std::env::args().skip(1)).collect::<Vec<_>>().join(" "),
        quiet: a.quiet,
    };
    let v = run_validate(&o).await?;
    print!("{}", summary_markdown(&summary(&v.cases)));
    for n in &v.notes {
        println!("note: {n}");
    }
    println!("\n{} cases in {:.1} s (import {:.1} s); seabeds from {}; files in {}", v.cases.len(), v.seconds, v.import_seconds, v.grouping, o.out.display());
    Ok(())
}

async fn cmd_demo(a: &DemoArgs) -> anyhow::Result<()> {
    let o = DemoOptions {
        server: a.server.clone(),
        protocol: if a.grpc { Protocol::Grpc } else { Protocol::Rest },
        out: a.out.clone(),
        duration: a.duration,
        distortion: a.distortion,
        noise: a.noise,
        seed: a.seed,
        rate_hz: a.rate_hz,
        quiet: a.quiet,
    };
    let t0 = std::time::Instant::now();
    let out = run_demo(&o).await?;
    println!("\naccuracy on the test pass, scored against the simulator's ground truth (m):\n{}", out.table);
    for n in &out.notes {
        println!("note: {n}");
    }
    println!("job {} took {:.1} s; demo {:.1} s; files in {}:", out.job, out.job_seconds, t0.elapsed().as_secs_f64(), o.out.display());
    for f in &out.files {
        println!("  {}", f.display());
    }
    Ok(())
}

fn sim_config(a: &SimulateArgs) -> anyhow::Result<SimConfig> {
    let mut cfg = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("reading {}: {e}", p.display()))?;
            serde_json::from_str::<SimConfig>(&text).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?
        }
        None => SimConfig::default(),
    };
    cfg.seed = a.seed;
    cfg.seabed.seed = a.seabed_seed.unwrap_or(a.seed as u32);
    cfg.seabed.distortion = a.distortion;
    cfg.sensors.range_std = a.noise;
    if let Some(t) = a.turbidity {
        cfg.sensors.turbidity = t;
    }
    cfg.current = CurrentParams::along_x(a.current, !a.against);
    cfg.duration = a.duration;
    if a.no_depth_hold {
        cfg.depth_hold.enabled = false;
    }
    cfg.input_kind = match a.input {
        InputVariant::Reference => InputKind::VelocityCommand,
        InputVariant::Control => InputKind::ThrusterCommand,
    };
    if a.config.is_none() {
        cfg.mission = match a.mission {
            MissionKind::Straight => Mission::straight(),
            MissionKind::Lawnmower => Mission::lawnmower(4, 40.0, 6.0),
            MissionKind::Chirp => Mission::chirp(),
            MissionKind::Station => Mission::station(),
        };
    }
    Ok(cfg)
}

fn cmd_simulate(a: &SimulateArgs) -> anyhow::Result<()> {
    let cfg = sim_config(a)?;
    let sim = simulate(&cfg).map_err(|e| anyhow::anyhow!("invalid simulator input: {e}"))?;
    let json = serde_json::to_vec(&sim.run)?;
    std::fs::write(&a.output, json).map_err(|e| anyhow::anyhow!("writing {}: {e}", a.output.display()))?;
    if let Some(dir) = &a.csv {
        let files = write_csv(&sim.run, dir)?;
        eprintln!("wrote {} CSV files into {}", files.len(), dir.display());
    }
    let r = &sim.report;
    println!("{}", serde_json::to_string_pretty(&serde_json::json!({
        "run": sim.run.name,
        "file": a.output,
        "seabed_id": sim.run.seabed_id,
        "report": r,
    }))?);
    Ok(())
}

fn cmd_seabed_stats(a: &SeabedStatsArgs) -> anyhow::Result<()> {
    use sdpgd_client::seabed_stats;
    let command = std::iter::once("sdpgd".to_string()).chain(std::env::args().skip(1)).collect::<Vec<_>>().join(" ");
    let base: sdpgd_client::sim::seabed::SeabedParams = match &a.seabed {
        Some(j) => serde_json::from_str(j).map_err(|e| anyhow::anyhow!("--seabed: {e}"))?,
        None => Default::default(),
    };
    base.validate("--seabed").map_err(|e| anyhow::anyhow!("{e}"))?;
    let (recorded, rows) = seabed_stats::compare_with_recordings(&a.recordings, a.manifest.as_deref(), &base, a.seeds)?;
    print!("{}", seabed_stats::table_markdown(&rows));
    if let Some(path) = &a.report {
        let body = seabed_stats::report_markdown(&command, &a.recordings, &base, a.seeds, &recorded, &rows);
        sdpgd_client::report::write_section(path, "seabeds", &body)?;
        eprintln!("wrote the `seabeds` section of {}", path.display());
    }
    let out: Vec<&str> = rows.iter().filter(|r| !r.failures.is_empty()).map(|r| r.label.as_str()).collect();
    if a.check && !out.is_empty() {
        anyhow::bail!("out of tolerance at {}", out.join(", "));
    }
    Ok(())
}

/// The file to read for `sdpgd import PATH`: the path itself, or, for a ROS 2 bag directory (as
/// `ros2 bag record` leaves it: `metadata.yaml` beside its storage files), its one storage file.
fn recording_file(path: &std::path::Path) -> anyhow::Result<PathBuf> {
    if !path.is_dir() {
        return Ok(path.to_path_buf());
    }
    if !path.join("metadata.yaml").is_file() {
        anyhow::bail!("{} is a directory without metadata.yaml: give a ROS1 bag, an MCAP file, or a ROS 2 bag directory", path.display());
    }
    let mut storage: Vec<PathBuf> = std::fs::read_dir(path)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| matches!(p.extension().and_then(|e| e.to_str()), Some("mcap" | "db3" | "zstd" | "zst")))
        .collect();
    storage.sort();
    match storage.as_slice() {
        [one] => Ok(one.clone()),
        [] => anyhow::bail!("the ROS 2 bag directory {} holds no storage file (.mcap or .db3)", path.display()),
        many => anyhow::bail!(
            "the ROS 2 bag directory {} is split into {} storage files; import them one by one (or merge them with `mcap merge`)",
            path.display(),
            many.len()
        ),
    }
}

/// The import report's roles as a table for the terminal: role, status, messages, span, topics.
fn role_table(r: &sdpgd_server::runs::import::ImportReport) -> String {
    use sdpgd_server::runs::import::RoleStatus;
    let mut out = format!("vehicle profile `{}`; roles:\n", r.profile);
    for role in &r.roles {
        let status = match role.status {
            RoleStatus::Imported => "imported",
            RoleStatus::AbsentOptional => "ABSENT (optional)",
            RoleStatus::NotUsed => "not used",
            RoleStatus::NotConfigured => "not configured",
        };
        let span = match (role.first_t, role.last_t) {
            (Some(a), Some(b)) => format!("{a:8.2} … {b:8.2} s"),
            _ => " ".repeat(21),
        };
        out.push_str(&format!("  {:<18} {:<18} {:>7} msgs  {span}  {}\n", role.role, status, role.messages, role.topics.join(", ")));
    }
    for n in &r.notes {
        out.push_str(&format!("  note: {n}\n"));
    }
    out
}

fn cmd_import(a: &ImportArgs) -> anyhow::Result<()> {
    use sdpgd_server::runs::import::{ImportOptions, import};
    let file = recording_file(&a.file)?;
    let bytes = std::fs::read(&file).map_err(|e| anyhow::anyhow!("reading {}: {e}", file.display()))?;
    let mut options = ImportOptions::default();
    if let Some(stem) = a.file.file_stem() {
        options.name = Some(stem.to_string_lossy().into_owned());
    }
    if let Some(p) = &a.profile {
        let text = if std::path::Path::new(p).is_file() {
            std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("reading --profile {p}: {e}"))?
        } else {
            p.clone()
        };
        options.apply_override("profile", &text).map_err(|e| anyhow::anyhow!("--profile {p}: {e}"))?;
    }
    for o in &a.overrides {
        let (key, value) = o.split_once('=').ok_or_else(|| anyhow::anyhow!("--set {o}: expected KEY=VALUE"))?;
        if key == "profile" {
            anyhow::bail!("--set profile=…: use --profile FILE|NAME");
        }
        options.apply_override(key, value).map_err(|e| anyhow::anyhow!("--set {o}: {e}"))?;
    }
    let mut imported = import(&bytes, &options).map_err(|e| anyhow::anyhow!("{}: {e}", a.file.display()))?;
    if let Some(tum) = &a.tum {
        use sdpgd_server::runs::import::tum::{TumOptions, attach_positions, read_tum};
        let text = std::fs::read_to_string(tum).map_err(|e| anyhow::anyhow!("reading {}: {e}", tum.display()))?;
        let alignment = match &a.tum_align {
            Some(p) => Some(
                serde_json::from_str(&std::fs::read_to_string(p).map_err(|e| anyhow::anyhow!("reading {}: {e}", p.display()))?)
                    .map_err(|e| anyhow::anyhow!("--tum-align {}: {e}", p.display()))?,
            ),
            None => None,
        };
        let o = TumOptions {
            frame: match a.tum_frame {
                Some(TumFrameArg::Enu) => sdpgd_server::runs::Frame::Enu,
                Some(TumFrameArg::Ned) => sdpgd_server::runs::Frame::Ned,
                None => anyhow::bail!("--tum needs --tum-frame (ned or enu)"),
            },
            time_offset_s: match a.tum_clock {
                TumClock::Bag => imported.report.start_time,
                TumClock::Run => 0.0,
            },
            alignment,
        };
        let tr = read_tum(&text, &o, imported.run.frame).map_err(|e| anyhow::anyhow!("{}: {e}", tum.display()))?;
        attach_positions(&mut imported.run, &tr).map_err(|e| anyhow::anyhow!("{}: {e}", tum.display()))?;
        imported.report.notes.push(format!("positions: {} poses from the TUM trajectory {}", tr.positions.len(), tum.display()));
    }
    std::fs::write(&a.output, serde_json::to_vec(&imported.run)?).map_err(|e| anyhow::anyhow!("writing {}: {e}", a.output.display()))?;
    eprint!("{}", role_table(&imported.report));
    println!("{}", serde_json::to_string_pretty(&serde_json::json!({"run": imported.run.name, "file": a.output, "report": imported.report}))?);
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Simulate(a) => cmd_simulate(a),
        Command::Import(a) => cmd_import(a),
        Command::SeabedStats(a) => cmd_seabed_stats(a),
        other => match tokio::runtime::Builder::new_multi_thread().enable_all().build() {
            Ok(rt) => rt.block_on(async {
                match other {
                    Command::Submit(a) => cmd_submit(a).await,
                    Command::Watch(a) => cmd_watch(a).await,
                    Command::Demo(a) => cmd_demo(a).await,
                    Command::Load(a) => cmd_load(a).await,
                    Command::Accuracy(a) => cmd_accuracy(a).await,
                    Command::Validate(a) => cmd_validate(a).await,
                    Command::Survey(a) => cmd_survey(a).await,
                    Command::Simulate(_) | Command::Import(_) | Command::SeabedStats(_) => unreachable!(),
                }
            }),
            Err(e) => Err(e.into()),
        },
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sdpgd: {e:#}");
            ExitCode::FAILURE
        }
    }
}
