//! The service's default job on a simulated run, stage by stage and row by row, without the
//! service around it: simulate, build the problem (`ProblemSpec::default()`: rows x, y, depth,
//! the samples as recorded, the evidence's noise choice), solve with `SolveSettings::default()`
//! (batched SDP warm start, GD, posterior). Prints, per row, σ_v chosen, the GD iterations and
//! stop reason, and the times; for measuring where a long run's time goes (issue 10).
//!
//! `cargo run --release --workspace --example run_timing -- [<duration_s>] [seed=<s>] [lawnmower] [warm=smoother|prior|sdp] [tol=<t>] [build-only]`
//! (`tol`: Clarabel's gap and feasibility tolerances for the SDP warm start, default the settings';
//! `build-only`: stop after building the problem and print a fingerprint of it.)
//!
//! `… run_timing -- job [reps=<n>]`: the load client's thesis-size job (`sdpgd load --mix 55
//! --steps 100`: the same simulated 55 s test pass, resampled at 2 Hz, cut to 100 samples) run
//! `n` times (default 20) through the service's job code in process (`exec::execute` with every
//! event and the result document serialised as the store does), without HTTP, the store or the
//! worker; prints the per-job CPU time and the median of each stage, for profiling (`perf
//! record`) what a job costs outside the transport.
use std::hash::{DefaultHasher, Hash, Hasher};
use std::sync::Mutex;
use std::time::Instant;

use estimator::{Control, SolveSettings, WarmStart};
use sdpgd_client::sim::mission::Mission;
use sdpgd_client::sim::{SimConfig, simulate};
use sdpgd_server::runs::problem::{ProblemSpec, build_problem};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("job") {
        let reps = args.iter().find_map(|a| a.strip_prefix("reps=").and_then(|s| s.parse().ok())).unwrap_or(20);
        // solver settings as a job's `settings` (e.g. `settings={"warm_start":{"kind":"smoother"}}`)
        let settings = args.iter().find_map(|a| a.strip_prefix("settings=")).map(|s| serde_json::from_str(s).expect("settings= must be JSON"));
        return thesis_job(reps, settings);
    }
    let duration: f64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(120.0);
    let seed: u64 = args.iter().find_map(|a| a.strip_prefix("seed=").and_then(|s| s.parse().ok())).unwrap_or(1);
    let mut config = SimConfig { seed, duration, ..SimConfig::default() };
    if args.iter().any(|a| a == "lawnmower") {
        let tracks = ((duration / 110.0).ceil() as usize).max(1);
        config.mission = Mission::lawnmower(tracks, 100.0, 5.0);
    }
    let warm = match args.iter().find_map(|a| a.strip_prefix("warm=")) {
        Some("smoother") => WarmStart::Smoother,
        Some("prior") => WarmStart::PriorMean,
        _ => SolveSettings::default().warm_start,
    };
    let t0 = Instant::now();
    let sim = simulate(&config).expect("simulate");
    let t_sim = t0.elapsed().as_secs_f64();
    let t0 = Instant::now();
    let built = build_problem(&sim.run, &ProblemSpec::default()).expect("build_problem");
    let t_build = t0.elapsed().as_secs_f64();
    println!("run {duration} s (seed {seed}): n_T = {}, simulate {t_sim:.2} s, build {t_build:.2} s", built.problem.n_t());
    for c in built.noise_choice.iter().flatten() {
        println!("  {}: sigma_v {:.3e}{}, step x{:.3e}, initial x{:.3e}", c.row, c.evidence.sigma_v, if c.evidence.sigma_v_at_floor { " (floor)" } else { "" }, c.evidence.step_factor, c.evidence.initial_factor);
    }
    if args.iter().any(|a| a == "build-only") {
        println!("fingerprint {:016x} (hash of the built problem's Debug text: equal = the same problem bit for bit)", fingerprint(&built));
        return;
    }
    let mut settings = SolveSettings { warm_start: warm, ..SolveSettings::default() };
    if let Some(tol) = args.iter().find_map(|a| a.strip_prefix("tol=").and_then(|t| t.parse::<f64>().ok())) {
        (settings.sdp.tol_gap_abs, settings.sdp.tol_gap_rel, settings.sdp.tol_feas) = (tol, tol, tol);
    }
    let t0 = Instant::now();
    let sol = estimator::solve(&built.problem, &settings, &Control::none(), &|_| {}).expect("solve");
    println!("solve {:.2} s, J {:.6}", t0.elapsed().as_secs_f64(), sol.cost);
    for e in &sol.parts {
        println!(
            "  part {:?}: warm {:.3} s, gd {:.3} s ({} it, {:?}, |g| {:.2e}), posterior {:.3} s, J_warm {:.6} J {:.6}",
            e.rows, e.timings.warm_start_s, e.timings.gd_s, e.iterations, e.stop_reason, e.gradient_norm, e.timings.posterior_s, e.cost_warm_start, e.cost
        );
    }
}

/// A hash of everything built (`{:?}` prints every f64 in its shortest round-trip form).
fn fingerprint(built: &sdpgd_server::runs::problem::BuiltProblem) -> u64 {
    let mut h = DefaultHasher::new();
    format!("{built:?}").hash(&mut h);
    h.finish()
}

/// The load client's thesis-size job, `reps` times through `exec::execute` (see the module note).
fn thesis_job(reps: usize, settings: Option<serde_json::Value>) {
    use sdpgd_client::sim::seabed::SeabedParams;
    use sdpgd_client::sim::sensors::SensorParams;
    use sdpgd_server::exec::{self, JobHooks, LoadedRuns};
    // as `client::load::run_load` makes the pool's test pass for `--mix 55`
    let config = SimConfig {
        seed: 100,
        duration: 55.0,
        name: Some("load-test-55s".into()),
        seabed: SeabedParams { distortion: 4, seed: 7, ..Default::default() },
        sensors: SensorParams { range_std: 0.1, ..Default::default() },
        ..Default::default()
    };
    let sim = simulate(&config).expect("simulate");
    let spec = sdpgd_client::jobs::JobSpec {
        rate_hz: Some(2.0),
        horizon: Some(serde_json::json!({"mode": "truncate", "max_steps": 100})),
        settings,
        ..Default::default()
    };
    let body = sdpgd_client::jobs::execute_body("run-1", None, &spec);
    let runs = LoadedRuns { run: sim.run, ..LoadedRuns::default() };
    let (mut cpu, mut wall, mut bytes) = (Vec::new(), Vec::new(), 0usize);
    let mut last = serde_json::Value::Null;
    let (c_all, t_all) = (cpu_seconds(), Instant::now());
    for _ in 0..reps {
        let (c0, t0) = (cpu_seconds(), Instant::now());
        let req = exec::decode_execute("sdpgd", &body).expect("decode");
        let events = Mutex::new(Vec::<String>::new());
        let event = |kind: &str, data: serde_json::Value| {
            // the store keeps an event's data as its JSON text
            events.lock().unwrap().push(format!("{kind} {data}"));
        };
        let progress = |_: &estimator::ProgressEvent| {};
        let hooks = JobHooks { progress: &progress, event: &event, cancel: estimator::CancelToken::new(), deadline: None };
        let doc = exec::execute(&req, Some(&runs), &hooks).expect("execute");
        let text = doc.to_string();
        bytes = text.len() + events.lock().unwrap().iter().map(String::len).sum::<usize>();
        cpu.push(cpu_seconds() - c0);
        wall.push(t0.elapsed().as_secs_f64());
        last = doc;
    }
    let (c_all, t_all) = (cpu_seconds() - c_all, t_all.elapsed().as_secs_f64());
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "thesis-size job x{reps}: CPU per job {:.1} ms (all jobs' CPU / {reps}; median of the 10 ms-resolution per-job counts {:.0}), wall median {:.1} ms ({t_all:.2} s in all), J {:.9}, {bytes} bytes of result + events",
        1e3 * c_all / reps as f64,
        1e3 * median(&mut cpu),
        1e3 * median(&mut wall),
        last["cost"].as_f64().unwrap_or(f64::NAN)
    );
    for p in last["parts"].as_array().into_iter().flatten() {
        let t = &p["timings_s"];
        println!(
            "  part {}: J {:.9}, {} ({} IPM it., worst batch {}), GD {} it.; warm {:.1} ms, gd {:.1} ms, posterior {:.1} ms",
            p["rows"], p["cost"].as_f64().unwrap_or(f64::NAN), p["warm_start"], p["sdp"]["iterations"], p["sdp"]["status"], p["iterations"],
            1e3 * t["warm_start"].as_f64().unwrap_or(f64::NAN), 1e3 * t["gd"].as_f64().unwrap_or(f64::NAN), 1e3 * t["posterior"].as_f64().unwrap_or(f64::NAN)
        );
    }
}

/// CPU time of this process (user + system, all threads), s.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    // fields after the command's closing parenthesis: utime is the 14th field, stime the 15th
    let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}
