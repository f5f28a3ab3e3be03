//! `sdpgd`: the simulator client of the sdpgd service.
//!
//! ```text
//! sdpgd simulate --mission straight --distortion 4 --noise 0.1 --current 0.2 --seed 1 --duration 55 -o run.json [--csv DIR]
//! sdpgd submit run.json --server http://127.0.0.1:8080 [--grpc]
//! sdpgd watch JOB --server URL [--grpc]
//! sdpgd demo [--server URL] [--out demo-out]
//! ```

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand, ValueEnum};
use sdpgd_client::sim::current::CurrentParams;
use sdpgd_client::sim::mission::Mission;
use sdpgd_client::sim::{SimConfig, simulate, write_csv};
use sdpgd_server::runs::InputKind;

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

#[derive(Subcommand)]
enum Command {
    /// Simulate a run and write it as JSON (and CSV).
    Simulate(SimulateArgs),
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Simulate(a) => cmd_simulate(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sdpgd: {e:#}");
            ExitCode::FAILURE
        }
    }
}
