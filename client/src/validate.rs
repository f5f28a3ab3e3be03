//! `sdpgd validate`: SDP-GD and the sonar-SLAM baseline on recorded runs, scored against the
//! runs' ground truth (issue 5, "Validation on the recorded runs").
//!
//! ## What it does
//!
//! 1. **Recordings and seabeds.** Every ROS1 bag (`.bag`) or MCAP file (`.mcap`) in `--bags` is
//!    a run. Which runs cross the same seabed comes from the manifest (`--manifest`, default
//!    `DIR/manifest.csv`; a CSV with a header and at least the columns `file` and `seabed`,
//!    optionally `current`; every listed file must exist, files not listed are left out and
//!    named in the notes). Without a manifest file the seabed is parsed from the file name: the
//!    **last** `_`-separated token of the form `D<n>` (`S0.22_D10_R0.5_D4_Test1.bag` → `D4`);
//!    a file without one is an error. The output says which of the two was used. Nothing about
//!    particular file names is built in.
//! 2. **Pairs.** Within each seabed, every ordered pair of different runs (map from one, test on
//!    the other), in file-name order: a seabed with runs A, B, C gives A→B, A→C, B→A, B→C, C→A,
//!    C→B. For the thesis runs that is Test1→Test2 and Test2→Test1, the Noise1/Noise2 runs (and
//!    the current-free runs against them) over D0, and the mislabelled files with the runs of
//!    the seabed they really crossed. `--seabeds` and `--limit` select a subset.
//! 3. **Import** with the service's importer (`sdpgd_server::runs::import`), the default UUV
//!    Simulator topic mapping with the velocity command's `surge`, `heave` and `yaw_rate`
//!    columns (the thesis' three inputs, [`THESIS_INPUT_COLUMNS`]; the other three twist
//!    components are zero on these runs), the manifest's seabed as `seabed_id`, and `ranges_noise_free`:
//!    the simulator adds no noise to the beam ranges (thesis-runs README), so the recorded ranges
//!    are the ground truth of the depth row (`ground_truth.ranges`), and `pose_gt` that of x, y.
//! 4. **Noise.** For each σ (`--noise`, default the thesis' 0, 0.01, 0.1, 0.5, 1.0 m), Gaussian
//!    noise N(0, σ²) is added to every beam range of both runs of a pair (a map run is a recorded
//!    run too), from a ChaCha8 generator seeded by `--seed`, the run's file name and σ: the same
//!    noisy copy of a run is used wherever it appears. Ranges that become ≤ 0 are flagged missing
//!    by the problem builder. The ground truth keeps the recorded ranges.
//! 5. **Jobs** through the service (an embedded server on loopback by default, `--server URL`
//!    for a running one): both noisy runs are uploaded, and one `sdpgd` job per case on the test
//!    run with `compare: ["sonar-slam", "sonar-slam-prefiltered", "smoothing-spline"]` and the map run (rows x, y,
//!    depth; `--input`, `--rate-hz`; every other problem option the service's default).
//! 6. **Scores** ([`crate::score::score_results`]): RMSE of x, y and of the depth beam's range
//!    (m), and R² of the range, against the ground truth at the problem's sample times, for
//!    SDP-GD (C_k x̄_k, the thesis' reconstruction, and the smoothed one), the `smoothing-spline`
//!    process, the sonar-SLAM baseline without and with its Butterworth pre-filter, the raw noisy
//!    range as a reference, and the diagnostic `oracle smoother (uses the truth)` (the spline with
//!    λ chosen against the truth; never ranked). The report states the targets of issue 16 per
//!    seabed ([`crate::score::target_table`]).
//!
//! Output folder: `cases.csv` and `cases.json` (every case and method), `tables.md` (the full
//! tables, per seabed, and the summary), `summary.csv`, `rmse_depth_vs_noise_<seabed>.png`,
//! and `profile_<test>_from_<map>_s<σ>.png` per case. `--report FILE` writes the summary and a
//! discussion into the `recorded` section of FILE (`docs/validation.md`); `--sysid` adds the
//! system-identification report ([`sysid_report`]) as the `sysid` section and `sysid.md`.

use std::collections::{HashMap, VecDeque};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, anyhow, bail};
use estimator::sysid::{self, FitReport, IdData, IdOptions, ModelStructure};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use sdpgd_server::runs::import::{ImportOptions, InputColumns, import};
use sdpgd_server::runs::problem::{InputChoice, ProblemSpec, build_problem};
use sdpgd_server::runs::{InputKind, Run};
use serde::{Deserialize, Serialize};

use crate::api::{Api, Protocol};
use crate::demo::EmbeddedServer;
use crate::jobs::{self, JobSpec};
use crate::plot;
use crate::score::{self, MethodScores};

/// The thesis' noise levels σ, m.
pub const THESIS_NOISES: [f64; 5] = [0.0, 0.01, 0.1, 0.5, 1.0];
/// The baselines each job compares with.
pub const COMPARE: [&str; 3] = ["sonar-slam", "sonar-slam-prefiltered", "smoothing-spline"];

/// Options of a validation.
#[derive(Clone, Debug)]
pub struct ValidateOptions {
    /// Folder of recordings.
    pub bags: PathBuf,
    /// Manifest; `None`: `bags/manifest.csv` when it exists, else seabeds from the file names.
    pub manifest: Option<PathBuf>,
    pub out: PathBuf,
    /// A running server; `None` starts an embedded one.
    pub server: Option<String>,
    pub protocol: Protocol,
    /// Bearer token of `server` (`SDPGD_AUTH_TOKEN`), if it requires one.
    pub token: Option<String>,
    /// Range noise levels σ, m.
    pub noises: Vec<f64>,
    /// Only these seabeds (empty: all).
    pub seabeds: Vec<String>,
    /// At most this many pairs (after the seabed filter, in order).
    pub limit: Option<usize>,
    pub seed: u64,
    /// `"reference"` or `"control"`.
    pub input: String,
    /// Uniform problem sample rate (the thesis' mode); `None`: the samples as recorded. The
    /// identification comparison (`sysid`) uses it as its rate (default 2 Hz).
    pub rate_hz: Option<f64>,
    /// Jobs submitted ahead of the one being followed.
    pub window: usize,
    /// Write the `recorded` section of this file.
    pub report: Option<PathBuf>,
    /// Also the system-identification report.
    pub sysid: bool,
    /// The command line, for the report.
    pub command: String,
    pub quiet: bool,
}

impl Default for ValidateOptions {
    fn default() -> Self {
        ValidateOptions {
            bags: PathBuf::from("../shared/data/thesis-runs/"),
            manifest: None,
            out: PathBuf::from("validate-out"),
            server: None,
            protocol: Protocol::Rest,
            token: None,
            noises: THESIS_NOISES.to_vec(),
            seabeds: vec![],
            limit: None,
            seed: 1,
            input: "reference".into(),
            rate_hz: None,
            window: 4,
            report: None,
            sysid: false,
            command: "sdpgd validate".into(),
            quiet: false,
        }
    }
}

/// One recording and the seabed it crossed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Recording {
    pub file: PathBuf,
    /// File stem, used as the run name.
    pub name: String,
    pub seabed: String,
    /// The manifest's `current` column, if any.
    pub current: Option<String>,
}

/// Where the seabed grouping came from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Grouping {
    /// The manifest file at this path.
    Manifest(PathBuf),
    /// The last `D<n>` token of each file name.
    FileNames,
}

impl std::fmt::Display for Grouping {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Grouping::Manifest(p) => write!(f, "the manifest {}", p.display()),
            Grouping::FileNames => write!(f, "the file names (last `D<n>` token; no manifest)"),
        }
    }
}

fn is_recording(p: &Path) -> bool {
    p.is_file() && matches!(p.extension().and_then(|e| e.to_str()), Some("bag" | "mcap"))
}

fn stem(p: &Path) -> String {
    p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

/// The seabed label in a file name: the last `_`-separated token `D<digits>` of its stem.
pub fn seabed_from_name(file_name: &str) -> Option<String> {
    let stem = file_name.rsplit_once('.').map_or(file_name, |(s, _)| s);
    stem.split('_')
        .filter(|t| t.len() > 1 && t.starts_with('D') && t[1..].chars().all(|c| c.is_ascii_digit()))
        .last()
        .map(str::to_string)
}

/// The recordings of `bags` with their seabeds (see the module docs), sorted by file name, the
/// grouping used, and notes (files left out).
pub fn recordings(bags: &Path, manifest: Option<&Path>) -> anyhow::Result<(Vec<Recording>, Grouping, Vec<String>)> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(bags)
        .with_context(|| format!("--bags {}: cannot list the folder", bags.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| is_recording(p))
        .collect();
    files.sort();
    let default_manifest = bags.join("manifest.csv");
    let manifest = match manifest {
        Some(m) => Some(m.to_path_buf()),
        None => default_manifest.is_file().then_some(default_manifest),
    };
    let mut notes = Vec::new();
    let mut out = Vec::new();
    let grouping = match manifest {
        Some(m) => {
            let mut rd = csv::ReaderBuilder::new()
                .trim(csv::Trim::All)
                .from_path(&m)
                .with_context(|| format!("--manifest {}: cannot read", m.display()))?;
            let headers = rd.headers().with_context(|| format!("{}: header line", m.display()))?.clone();
            let col = |name: &str| headers.iter().position(|h| h == name);
            let (fc, sc, cc) = (
                col("file").ok_or_else(|| anyhow!("{}: line 1: no `file` column (found {:?})", m.display(), headers.iter().collect::<Vec<_>>()))?,
                col("seabed").ok_or_else(|| anyhow!("{}: line 1: no `seabed` column (found {:?})", m.display(), headers.iter().collect::<Vec<_>>()))?,
                col("current"),
            );
            let mut listed = std::collections::HashSet::new();
            for (i, rec) in rd.records().enumerate() {
                let line = i + 2;
                let rec = rec.with_context(|| format!("{}: line {line}", m.display()))?;
                let file = rec.get(fc).unwrap_or("").to_string();
                let seabed = rec.get(sc).unwrap_or("").to_string();
                if file.is_empty() {
                    bail!("{}: line {line}: `file` is empty", m.display());
                }
                if seabed.is_empty() {
                    bail!("{}: line {line}: `seabed` of {file} is empty", m.display());
                }
                let path = bags.join(&file);
                if !is_recording(&path) {
                    bail!("{}: line {line}: {file} is not a .bag or .mcap file in {}", m.display(), bags.display());
                }
                if !listed.insert(file.clone()) {
                    bail!("{}: line {line}: {file} is listed twice", m.display());
                }
                let current = cc.and_then(|c| rec.get(c)).filter(|s| !s.is_empty()).map(str::to_string);
                out.push(Recording { name: stem(&path), file: path, seabed, current });
            }
            for f in &files {
                let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                if !listed.contains(&name) {
                    notes.push(format!("{name}: not in the manifest, left out"));
                }
            }
            Grouping::Manifest(m)
        }
        None => {
            for f in &files {
                let name = f.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                let seabed = seabed_from_name(&name)
                    .ok_or_else(|| anyhow!("{name}: no manifest in {} and no `_D<n>_` seabed label in the file name", bags.display()))?;
                out.push(Recording { name: stem(f), file: f.clone(), seabed, current: None });
            }
            Grouping::FileNames
        }
    };
    if out.is_empty() {
        bail!("--bags {}: no .bag or .mcap recordings", bags.display());
    }
    out.sort_by(|a, b| a.file.cmp(&b.file));
    Ok((out, grouping, notes))
}

/// A (map, test) pair: indices into the recordings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Pair {
    pub map: usize,
    pub test: usize,
}

/// Every ordered pair of different recordings over the same seabed, seabeds in order of their
/// first recording, then map and test in file order; `seabeds` (if not empty) and `limit` filter.
pub fn pairs(recs: &[Recording], seabeds: &[String], limit: Option<usize>) -> Vec<Pair> {
    let mut order: Vec<&str> = Vec::new();
    for r in recs {
        if !order.contains(&r.seabed.as_str()) {
            order.push(&r.seabed);
        }
    }
    let mut out = Vec::new();
    for s in order {
        if !seabeds.is_empty() && !seabeds.iter().any(|x| x == s) {
            continue;
        }
        let idx: Vec<usize> = (0..recs.len()).filter(|&i| recs[i].seabed == s).collect();
        for &m in &idx {
            for &t in &idx {
                if m != t {
                    out.push(Pair { map: m, test: t });
                }
            }
        }
    }
    if let Some(n) = limit {
        out.truncate(n);
    }
    out
}

/// The velocity-command columns the validation keeps (the thesis' and the simulator's inputs).
pub const THESIS_INPUT_COLUMNS: [&str; 3] = ["surge", "heave", "yaw_rate"];

/// Import a recording as a run (see the module docs for the options).
pub fn import_recording(r: &Recording) -> anyhow::Result<Run> {
    let bytes = std::fs::read(&r.file).with_context(|| format!("reading {}", r.file.display()))?;
    let mut options = ImportOptions { name: Some(r.name.clone()), seabed_id: Some(r.seabed.clone()), ranges_noise_free: true, ..Default::default() };
    // The thesis' three velocity inputs (surge, heave, yaw rate), as the simulator commands:
    // the model then has the thesis' 18 / 72 parameters (all six twist components give 27 / 90).
    options.topics.input_columns = InputColumns::Named(THESIS_INPUT_COLUMNS.iter().map(|c| c.to_string()).collect());
    let imported = import(&bytes, &options).map_err(|e| anyhow!("{}: {e}", r.file.display()))?;
    Ok(imported.run)
}

/// FNV-1a of a string (a stable seed component; `DefaultHasher` is not stable across releases).
fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// `run` with N(0, σ²) added to every valid beam range, seeded by `seed`, the run's name and σ;
/// the ground truth (the recorded ranges) is kept. σ = 0 returns the run unchanged.
pub fn with_range_noise(run: &Run, sigma: f64, seed: u64) -> anyhow::Result<Run> {
    if !(sigma.is_finite() && sigma >= 0.0) {
        bail!("noise σ = {sigma}: must be a finite number ≥ 0");
    }
    let mut out = run.clone();
    out.name = format!("{} sigma={sigma}", run.name);
    if sigma == 0.0 {
        return Ok(out);
    }
    let ranges = out.ranges.as_mut().ok_or_else(|| anyhow!("{}: the run has no ranges to add noise to", run.name))?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ fnv1a(&run.name) ^ sigma.to_bits().rotate_left(17));
    let normal = Normal::new(0.0, sigma).map_err(|e| anyhow!("noise σ = {sigma}: {e}"))?;
    for row in &mut ranges.values {
        for v in row.iter_mut().flatten() {
            *v += normal.sample(&mut rng);
        }
    }
    Ok(out)
}

/// One scored case.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ValidationCase {
    pub seabed: String,
    pub map: String,
    pub test: String,
    pub noise: f64,
    pub job: String,
    pub scores: Vec<MethodScores>,
    /// Seconds from submission to the results.
    pub job_seconds: f64,
    pub error: Option<String>,
}

/// What a validation produced.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ValidationOutcome {
    pub grouping: String,
    pub recordings: Vec<Recording>,
    pub cases: Vec<ValidationCase>,
    pub notes: Vec<String>,
    /// Wall time: import, all jobs, scoring and plots, s.
    pub seconds: f64,
    pub import_seconds: f64,
    pub files: Vec<PathBuf>,
}

struct Pending {
    pair: Pair,
    sigma: f64,
    job: String,
    test: Run,
    submitted: Instant,
}

/// Run the validation (see the module docs).
pub async fn run_validate(o: &ValidateOptions) -> anyhow::Result<ValidationOutcome> {
    let t0 = Instant::now();
    if o.noises.is_empty() {
        bail!("--noise: give at least one σ");
    }
    if let Some(s) = o.noises.iter().find(|s| !(s.is_finite() && **s >= 0.0)) {
        bail!("--noise: σ = {s} must be a finite number ≥ 0");
    }
    if o.input != "reference" && o.input != "control" {
        bail!("--input: `{}` is neither `reference` nor `control`", o.input);
    }
    if o.rate_hz.is_some_and(|r| !(r.is_finite() && r > 0.0)) {
        bail!("--rate-hz: must be a positive number");
    }
    let (recs, grouping, mut notes) = recordings(&o.bags, o.manifest.as_deref())?;
    if let Some(s) = o.seabeds.iter().find(|s| !recs.iter().any(|r| &r.seabed == *s)) {
        bail!("--seabeds: no recording over seabed `{s}` (seabeds from {grouping})");
    }
    let pairs = pairs(&recs, &o.seabeds, o.limit);
    if pairs.is_empty() {
        bail!("no pair of recordings over the same seabed (seabeds from {grouping}): validation maps from one run and tests on another");
    }
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    if !o.quiet {
        eprintln!("{} recordings, seabeds from {grouping}; {} pairs × {} noise levels", recs.len(), pairs.len(), o.noises.len());
    }

    // Import the recordings the pairs use (in parallel, on blocking threads).
    let ti = Instant::now();
    let mut used: Vec<usize> = pairs.iter().flat_map(|p| [p.map, p.test]).collect();
    used.sort();
    used.dedup();
    let mut tasks = Vec::new();
    for &i in &used {
        let r = recs[i].clone();
        tasks.push((i, tokio::task::spawn_blocking(move || import_recording(&r))));
    }
    let mut runs: HashMap<usize, Run> = HashMap::new();
    for (i, t) in tasks {
        let run = t.await.map_err(|e| anyhow!("import task: {e}"))??;
        let want = match o.input.as_str() {
            "control" => InputKind::ThrusterCommand,
            _ => InputKind::VelocityCommand,
        };
        if run.input_kind != Some(want) {
            bail!("{}: imported inputs are {:?}, --input {} needs {want:?}", recs[i].file.display(), run.input_kind, o.input);
        }
        runs.insert(i, run);
    }
    let import_seconds = ti.elapsed().as_secs_f64();
    if !o.quiet {
        eprintln!("imported {} recordings in {import_seconds:.1} s", used.len());
    }

    let embedded = match &o.server {
        Some(_) => None,
        None => Some(EmbeddedServer::start().await?),
    };
    let url = match (&o.server, &embedded) {
        (Some(u), _) => u.clone(),
        (None, Some(e)) => if o.protocol == Protocol::Grpc { e.grpc_url.clone() } else { e.http_url.clone() },
        _ => unreachable!(),
    };
    let result = run_jobs(o, &url, &recs, &pairs, &runs).await;
    if let Some(e) = embedded {
        e.stop().await?;
    }
    let cases = result?;
    let files = write_outputs(o, &recs, &cases)?;
    let failed = cases.iter().filter(|c| c.error.is_some()).count();
    if failed > 0 {
        notes.push(format!("{failed} of {} cases failed (see cases.csv)", cases.len()));
    }
    let mut outcome = ValidationOutcome {
        grouping: grouping.to_string(),
        recordings: recs,
        cases,
        notes,
        seconds: 0.0,
        import_seconds,
        files,
    };
    outcome.seconds = t0.elapsed().as_secs_f64();
    std::fs::write(o.out.join("cases.json"), serde_json::to_vec_pretty(&outcome)?)?;
    if let Some(p) = &o.report {
        crate::report::write_section(p, "recorded", &report_section(o, &outcome))?;
    }
    if o.sysid {
        let text = sysid_report(o, &outcome.recordings, &pairs, &runs)?;
        std::fs::write(o.out.join("sysid.md"), &text)?;
        if let Some(p) = &o.report {
            crate::report::write_section(p, "sysid", &text)?;
        }
    }
    Ok(outcome)
}

async fn run_jobs(o: &ValidateOptions, url: &str, recs: &[Recording], pairs: &[Pair], runs: &HashMap<usize, Run>) -> anyhow::Result<Vec<ValidationCase>> {
    let mut api = Api::connect_with_token(url, o.protocol, o.token.as_deref()).await?;
    let mut uploaded: HashMap<(usize, u64), (String, Run)> = HashMap::new();
    let spec = JobSpec { input: o.input.clone(), rate_hz: o.rate_hz, compare: COMPARE.iter().map(|s| s.to_string()).collect(), ..Default::default() };
    let mut todo: VecDeque<(Pair, f64)> = pairs.iter().flat_map(|p| o.noises.iter().map(move |s| (*p, *s))).collect();
    let total = todo.len();
    let mut pending: VecDeque<Pending> = VecDeque::new();
    let mut out = Vec::new();
    loop {
        while pending.len() < o.window.max(1) {
            let Some((pair, sigma)) = todo.pop_front() else { break };
            let mut ids = Vec::new();
            for i in [pair.map, pair.test] {
                let key = (i, sigma.to_bits());
                if !uploaded.contains_key(&key) {
                    let noisy = with_range_noise(&runs[&i], sigma, o.seed)?;
                    let id = jobs::upload(&mut api, &noisy).await.with_context(|| format!("uploading {}", noisy.name))?;
                    uploaded.insert(key, (id, noisy));
                }
                ids.push(uploaded[&key].0.clone());
            }
            let body = jobs::execute_body(&ids[1], Some(&ids[0]), &spec);
            let job = jobs::submit(&mut api, "sdpgd", &body).await.with_context(|| format!("submitting {} from {}", recs[pair.test].name, recs[pair.map].name))?;
            let test = uploaded[&(pair.test, sigma.to_bits())].1.clone();
            pending.push_back(Pending { pair, sigma, job, test, submitted: Instant::now() });
        }
        let Some(p) = pending.pop_front() else { break };
        let (map, test) = (&recs[p.pair.map], &recs[p.pair.test]);
        let scored = async {
            jobs::follow(&mut api, &p.job, true).await?;
            let results = api.results(&p.job).await?;
            let secs = p.submitted.elapsed().as_secs_f64();
            let (scores, profiles) = score::score_results(&p.test, &results, 0)?;
            Ok::<_, anyhow::Error>((scores, profiles, secs))
        }
        .await;
        let mut case = ValidationCase { seabed: test.seabed.clone(), map: map.name.clone(), test: test.name.clone(), noise: p.sigma, job: p.job.clone(), scores: vec![], job_seconds: p.submitted.elapsed().as_secs_f64(), error: None };
        match scored {
            Ok((scores, profiles, secs)) => {
                let path = o.out.join(format!("profile_{}_from_{}_s{}.png", test.name, map.name, p.sigma));
                if let Err(e) = plot::profile_png(&path, &profiles, &format!("{} (map {}), σ = {} m", test.name, map.name, p.sigma)) {
                    eprintln!("plot {}: {e}", path.display());
                }
                case.scores = scores;
                case.job_seconds = secs;
            }
            Err(e) => case.error = Some(format!("{e:#}")),
        }
        if !o.quiet {
            let sd = case.scores.iter().find(|m| m.method.starts_with("sdpgd (C")).and_then(|m| m.rmse_depth);
            let ss = case.scores.iter().find(|m| m.method == "sonar-slam").and_then(|m| m.rmse_depth);
            eprintln!(
                "[{}/{total}] {} ← map {} σ = {}: {}",
                out.len() + 1,
                test.name,
                map.name,
                p.sigma,
                match &case.error {
                    Some(e) => format!("failed: {e}"),
                    None => format!("depth RMSE sdpgd {} sonar-slam {} ({:.1} s)", fmt(sd), fmt(ss), case.job_seconds),
                }
            );
        }
        out.push(case);
    }
    Ok(out)
}

fn fmt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.4}")).unwrap_or_else(|| "—".into())
}

fn cell(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.4}")).unwrap_or_default()
}

/// Mean of each score over the cases of one (seabed, σ, method).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SummaryRow {
    pub seabed: String,
    pub noise: f64,
    pub method: String,
    /// Cases averaged (scored ones).
    pub pairs: usize,
    pub rmse_x: Option<f64>,
    pub rmse_y: Option<f64>,
    pub rmse_depth: Option<f64>,
    pub r2_depth: Option<f64>,
}

fn mean(v: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Vec<f64> = v.flatten().filter(|x| x.is_finite()).collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn methods_in(cases: &[ValidationCase]) -> Vec<String> {
    let mut m: Vec<String> = Vec::new();
    for c in cases {
        for s in &c.scores {
            if !m.contains(&s.method) {
                m.push(s.method.clone());
            }
        }
    }
    m
}

/// The summary: per seabed (in order of appearance), σ and method, the mean over its pairs.
pub fn summary(cases: &[ValidationCase]) -> Vec<SummaryRow> {
    let mut seabeds: Vec<&str> = Vec::new();
    for c in cases {
        if !seabeds.contains(&c.seabed.as_str()) {
            seabeds.push(&c.seabed);
        }
    }
    let mut noises: Vec<f64> = cases.iter().map(|c| c.noise).collect();
    noises.sort_by(f64::total_cmp);
    noises.dedup();
    let methods = methods_in(cases);
    let mut out = Vec::new();
    for s in seabeds {
        for &n in &noises {
            for m in &methods {
                let sc: Vec<&MethodScores> = cases.iter().filter(|c| c.seabed == s && c.noise == n).flat_map(|c| c.scores.iter().filter(|x| &x.method == m)).collect();
                if sc.is_empty() {
                    continue;
                }
                out.push(SummaryRow {
                    seabed: s.to_string(),
                    noise: n,
                    method: m.clone(),
                    pairs: sc.len(),
                    rmse_x: mean(sc.iter().map(|x| x.rmse_x)),
                    rmse_y: mean(sc.iter().map(|x| x.rmse_y)),
                    rmse_depth: mean(sc.iter().map(|x| x.rmse_depth)),
                    r2_depth: mean(sc.iter().map(|x| x.r2_depth)),
                });
            }
        }
    }
    out
}

/// The summary as a Markdown table (the shape of the thesis' Tables 7-1 to 7-4).
pub fn summary_markdown(rows: &[SummaryRow]) -> String {
    let mut s = String::from("| seabed | σ (m) | method | pairs | RMSE x (m) | RMSE y (m) | RMSE depth (m) | R² depth |\n|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        let f = |v: Option<f64>| v.map(|x| format!("{x:.4}")).unwrap_or_else(|| "—".into());
        let _ = writeln!(s, "| {} | {} | {} | {} | {} | {} | {} | {} |", r.seabed, r.noise, r.method, r.pairs, f(r.rmse_x), f(r.rmse_y), f(r.rmse_depth), f(r.r2_depth));
    }
    s
}

/// Every case as a Markdown table.
pub fn cases_markdown(cases: &[ValidationCase]) -> String {
    let mut s = String::from("| seabed | test | map | σ (m) | method | RMSE x (m) | RMSE y (m) | RMSE depth (m) | R² depth |\n|---|---|---|---|---|---|---|---|---|\n");
    for c in cases {
        if let Some(e) = &c.error {
            let _ = writeln!(s, "| {} | {} | {} | {} | failed: {} | | | | |", c.seabed, c.test, c.map, c.noise, e.replace('|', "/").replace('\n', " "));
            continue;
        }
        for m in &c.scores {
            let f = |v: Option<f64>| v.map(|x| format!("{x:.4}")).unwrap_or_else(|| "—".into());
            let _ = writeln!(s, "| {} | {} | {} | {} | {} | {} | {} | {} | {} |", c.seabed, c.test, c.map, c.noise, m.method, f(m.rmse_x), f(m.rmse_y), f(m.rmse_depth), f(m.r2_depth));
        }
    }
    s
}

fn write_outputs(o: &ValidateOptions, recs: &[Recording], cases: &[ValidationCase]) -> anyhow::Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let mut csv_text = String::from("seabed,test,map,noise,method,rmse_x,rmse_y,rmse_depth,r2_depth,n_depth,job,job_seconds,error\n");
    for c in cases {
        if c.scores.is_empty() {
            let _ = writeln!(csv_text, "{},{},{},{},,,,,,,{},{:.3},\"{}\"", c.seabed, c.test, c.map, c.noise, c.job, c.job_seconds, c.error.clone().unwrap_or_default().replace('"', "'"));
        }
        for m in &c.scores {
            let _ = writeln!(
                csv_text,
                "{},{},{},{},\"{}\",{},{},{},{},{},{},{:.3},",
                c.seabed, c.test, c.map, c.noise, m.method, cell(m.rmse_x), cell(m.rmse_y), cell(m.rmse_depth), cell(m.r2_depth), m.n_depth, c.job, c.job_seconds
            );
        }
    }
    let p = o.out.join("cases.csv");
    std::fs::write(&p, csv_text)?;
    files.push(p);
    let rows = summary(cases);
    let mut sum_csv = String::from("seabed,noise,method,pairs,rmse_x,rmse_y,rmse_depth,r2_depth\n");
    for r in &rows {
        let _ = writeln!(sum_csv, "{},{},\"{}\",{},{},{},{},{}", r.seabed, r.noise, r.method, r.pairs, cell(r.rmse_x), cell(r.rmse_y), cell(r.rmse_depth), cell(r.r2_depth));
    }
    let p = o.out.join("summary.csv");
    std::fs::write(&p, sum_csv)?;
    files.push(p);
    let mut md = String::from("# Validation on recorded runs\n\nScored against ground truth (`pose_gt`; the recorded, noise-free ranges). Mean over the ordered pairs of each seabed:\n\n");
    md.push_str(&summary_markdown(&rows));
    md.push_str("\n## Every case\n\n");
    md.push_str(&cases_markdown(cases));
    md.push_str("\n## Recordings\n\n| file | seabed | current |\n|---|---|---|\n");
    for r in recs {
        let _ = writeln!(md, "| {} | {} | {} |", r.file.file_name().map(|n| n.to_string_lossy()).unwrap_or_default(), r.seabed, r.current.as_deref().unwrap_or(""));
    }
    let p = o.out.join("tables.md");
    std::fs::write(&p, md)?;
    files.push(p);
    // Depth RMSE against σ per seabed and method (mean over pairs).
    let mut noises: Vec<f64> = rows.iter().map(|r| r.noise).collect();
    noises.sort_by(f64::total_cmp);
    noises.dedup();
    let mut seabeds: Vec<&str> = Vec::new();
    for r in &rows {
        if !seabeds.contains(&r.seabed.as_str()) {
            seabeds.push(&r.seabed);
        }
    }
    for s in seabeds {
        let mut methods: Vec<&str> = Vec::new();
        for r in rows.iter().filter(|r| r.seabed == s) {
            if !methods.contains(&r.method.as_str()) {
                methods.push(&r.method);
            }
        }
        let series: Vec<(String, Vec<f64>)> = methods
            .iter()
            .map(|m| {
                (m.to_string(), noises.iter().map(|n| rows.iter().find(|r| r.seabed == s && r.method == *m && r.noise == *n).and_then(|r| r.rmse_depth).unwrap_or(f64::NAN)).collect())
            })
            .collect();
        let p = o.out.join(format!("rmse_depth_vs_noise_{s}.png"));
        match plot::lines_png(&p, &noises, &series, &format!("seabed {s}: depth RMSE vs range noise (mean over pairs)"), "range noise σ (m)", "depth RMSE vs ground truth (m)") {
            Ok(()) => files.push(p),
            Err(e) => eprintln!("plot {}: {e}", p.display()),
        }
    }
    Ok(files)
}

/// The targets of issue 16 per seabed from the summary (means over each seabed's pairs).
pub fn targets_markdown(rows: &[SummaryRow]) -> String {
    let mut seabeds: Vec<String> = Vec::new();
    let mut noises: Vec<f64> = Vec::new();
    let mut sonar: Vec<String> = Vec::new();
    for r in rows {
        if !seabeds.contains(&r.seabed) {
            seabeds.push(r.seabed.clone());
        }
        if !noises.contains(&r.noise) {
            noises.push(r.noise);
        }
        if r.method.starts_with("sonar-slam") && !sonar.contains(&r.method) {
            sonar.push(r.method.clone());
        }
    }
    noises.sort_by(f64::total_cmp);
    let lookup = |s: &str, n: f64, m: &str| rows.iter().find(|r| r.seabed == s && r.noise == n && r.method == m).and_then(|r| r.rmse_depth);
    score::target_table(&seabeds, &noises, &sonar, &lookup)
}

fn build_profile() -> &'static str {
    if cfg!(debug_assertions) { "debug build" } else { "release build" }
}

fn server_description(o: &ValidateOptions) -> String {
    match &o.server {
        Some(u) => format!("server {u}"),
        None => "embedded server".into(),
    }
}

fn report_section(o: &ValidateOptions, v: &ValidationOutcome) -> String {
    let rows = summary(&v.cases);
    let mut s = String::new();
    let _ = writeln!(s, "## Recorded runs (`sdpgd validate`)\n");
    let _ = writeln!(
        s,
        "Generated by `{}` on {} ({}, {}), {}; {} recordings, {} cases ({} pairs × {} noise levels), {:.0} s wall time including {:.1} s of import. \
         Seabeds from {}.\n",
        o.command,
        crate::accuracy::machine_description(),
        build_profile(),
        server_description(o),
        sdpgd_server::model::rfc3339(sdpgd_server::model::now_ms()),
        v.recordings.len(),
        v.cases.len(),
        v.cases.len() / o.noises.len().max(1),
        o.noises.len(),
        v.seconds,
        v.import_seconds,
        v.grouping
    );
    let _ = writeln!(
        s,
        "Method (module docs of `client/src/validate.rs`): every ordered pair of different runs over the same seabed (map from one, test \
         on the other); range noise N(0, σ²) added to every beam range of both runs (seed {}); one `sdpgd` job per case through the \
         service, {} input on {}, rows x, y, depth, default problem options, with the sonar-SLAM baseline without (`sonar-slam`) and \
         with its Butterworth pre-filter (`sonar-slam-prefiltered`) and the `smoothing-spline` process (each row smoothed by a cubic \
         smoothing spline, λ by the marginal likelihood, no truth used). Scores are against **ground truth**, not against the noisy \
         measurements as in the thesis: x, y against `pose_gt`; depth as the range of `dvl_sonar0` against the recorded range (the \
         simulator adds no range noise), at the problem's sample times. `sdpgd (C_k x̄_k)` is the thesis' reconstruction; \
         `raw measurement` is the noisy range itself at the sample times (with the samples as recorded, the beam's own samples: its RMSE is about σ, 0 at σ = 0); \
         `oracle smoother (uses the truth)` is the smoothing spline of that raw range with λ chosen against the truth, the best any \
         smoothing spline could do: a diagnostic, never ranked. Mean over the pairs of each seabed:\n",
        o.seed, o.input, crate::accuracy::sampling_words(o.rate_hz)
    );
    s.push_str(&summary_markdown(&rows));
    s.push('\n');
    let _ = writeln!(s, "### Targets (issue 16)\n");
    s.push_str(crate::accuracy::TARGETS_NOTE);
    s.push_str(&targets_markdown(&rows));
    s.push('\n');
    // Discussion: facts computed from the table.
    let mut lines = Vec::new();
    let by = |m: &str, n: f64| -> Vec<f64> { rows.iter().filter(|r| r.method == m && r.noise == n).filter_map(|r| r.rmse_depth).collect() };
    let mut noises: Vec<f64> = rows.iter().map(|r| r.noise).collect();
    noises.sort_by(f64::total_cmp);
    noises.dedup();
    let avg = |v: &[f64]| if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 };
    for &n in &noises {
        let sd = by("sdpgd (C_k x̄_k)", n);
        let sm = by("sdpgd (smoothed)", n);
        let ss = by("sonar-slam", n);
        let sp = by("sonar-slam-prefiltered", n);
        let sl = by(score::SPLINE, n);
        let or = by(score::ORACLE, n);
        let raw = by("raw measurement", n);
        lines.push(format!(
            "σ = {n} m: depth RMSE, mean over seabeds: SDP-GD C_k x̄_k {:.3} m, smoothed {:.3} m, smoothing-spline {:.3} m, sonar-SLAM {:.3} m, pre-filtered {:.3} m, raw {:.3} m (oracle smoother, uses the truth: {:.3} m)",
            avg(&sd),
            avg(&sm),
            avg(&sl),
            avg(&ss),
            avg(&sp),
            avg(&raw),
            avg(&or)
        ));
    }
    let mut wins = (0, 0);
    for c in &v.cases {
        let g = |m: &str| c.scores.iter().find(|x| x.method == m).and_then(|x| x.rmse_depth);
        if let (Some(a), Some(b)) = (g("sdpgd (C_k x̄_k)"), g("sonar-slam")) {
            wins.1 += 1;
            if a < b {
                wins.0 += 1;
            }
        }
    }
    let _ = writeln!(s, "Discussion (computed from the cases):\n");
    for l in lines {
        let _ = writeln!(s, "- {l}.");
    }
    let _ = writeln!(s, "- SDP-GD (C_k x̄_k) has the lower depth RMSE than the unfiltered sonar-SLAM baseline in {} of {} cases.", wins.0, wins.1);
    let raw_better: Vec<String> = noises
        .iter()
        .filter(|&&n| {
            let (a, b) = (avg(&by("sdpgd (C_k x̄_k)", n)), avg(&by("raw measurement", n)));
            b < a
        })
        .map(|n| n.to_string())
        .collect();
    if !raw_better.is_empty() {
        let _ = writeln!(
            s,
            "- At σ ∈ {{{}}} m the raw noisy range is closer to the truth (mean over seabeds) than SDP-GD's reconstruction: there the \
             reconstruction's own error (the output map and the nominal state of a model identified from the run) exceeds the added noise.",
            raw_better.join(", ")
        );
    }
    let mut pf = (0, 0);
    for c in &v.cases {
        let g = |m: &str| c.scores.iter().find(|x| x.method == m).and_then(|x| x.rmse_depth);
        if let (Some(a), Some(b)) = (g("sonar-slam-prefiltered"), g("sonar-slam")) {
            pf.1 += 1;
            if a > b {
                pf.0 += 1;
            }
        }
    }
    if pf.1 > 0 {
        let _ = writeln!(
            s,
            "- The pre-filtered sonar-SLAM baseline has the higher depth RMSE of the two baselines in {} of {} cases: its Butterworth \
             pre-filter (the service's default cutoff, 0.1 Hz) removes the map's seabed relief faster than that along the track together with the noise.",
            pf.0, pf.1
        );
    }
    let failed = v.cases.iter().filter(|c| c.error.is_some()).count();
    if failed > 0 {
        let _ = writeln!(s, "- {failed} cases failed; their errors are in `cases.csv` of the output folder.");
    }
    for n in &v.notes {
        let _ = writeln!(s, "- Note: {n}.");
    }
    let _ = writeln!(
        s,
        "\nThe output folder also has every case (`cases.csv`, `tables.md`), `summary.csv`, depth RMSE against σ per seabed \
         (`rmse_depth_vs_noise_<seabed>.png`) and the range profile of every case (`profile_*.png`)."
    );
    s
}

// --- system identification -------------------------------------------------------------------

/// Identification data (measured state, inputs) of a run at `rate_hz`, as the problem builder
/// prepares it (dead reckoning, resampling).
pub fn id_data(run: &Run, input: InputChoice, rate_hz: f64) -> anyhow::Result<IdData> {
    let spec = ProblemSpec { input, rate_hz: Some(rate_hz), ..Default::default() };
    let b = build_problem(run, &spec).map_err(|e| anyhow!("{}: {e}", run.name))?;
    // Body-frame velocities when the attitude is known at every sample (as the problem builder
    // identifies), else world-frame.
    let attitude = b.attitude.iter().all(|a| a.iter().all(|v| v.is_finite())).then_some(b.attitude);
    Ok(IdData { states: b.measured_state, inputs: b.inputs, dt: 1.0 / rate_hz, attitude })
}

/// One identification: model structure, where the data came from, the report.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SysIdCase {
    pub source: String,
    pub identification_data: String,
    pub validation_data: String,
    /// The water current of the identification and the validation run (manifest), when known.
    pub currents: Option<(String, String)>,
    pub report: sysid::IdentificationReport,
}

fn fit_rows(s: &mut String, label: &str, f: &FitReport) {
    let p = |v: &[f64]| v.iter().map(|x| format!("{x:.1}")).collect::<Vec<_>>().join(" | ");
    let r = |v: &[f64]| v.iter().map(|x| format!("{x:.4}")).collect::<Vec<_>>().join(" | ");
    let _ = writeln!(s, "| {label} | fit % | {} |", p(&f.fit_percent));
    let _ = writeln!(s, "| {label} | RMSE | {} |", r(&f.rmse));
}

/// Identify grey box and black box on `id`, validate on `val`.
fn identify_both(
    source: &str,
    id_name: &str,
    val_name: &str,
    currents: Option<(String, String)>,
    id: &IdData,
    val: &IdData,
) -> anyhow::Result<Vec<SysIdCase>> {
    let mut out = Vec::new();
    for structure in [ModelStructure::GreyBox, ModelStructure::BlackBox] {
        let m = sysid::identify(id, Some(val), &IdOptions { structure, ..IdOptions::default() }).map_err(|e| anyhow!("{source}: {structure:?}: {e}"))?;
        out.push(SysIdCase {
            source: source.into(),
            identification_data: id_name.into(),
            validation_data: val_name.into(),
            currents: currents.clone(),
            report: m.report,
        });
    }
    Ok(out)
}

/// The system-identification report (the shape of the thesis' Tables 5-1 and 5-2): grey box (18
/// parameters with 3 inputs) and black box (72) identified by least squares plus simulation-error
/// refinement (`estimator::sysid`), fit % (NRMSE) and RMSE of the free-run simulation per state,
/// on the identification data and on separate validation data. Sources: (a) two 120 s chirp
/// runs of the simulator (`sim::Mission::chirp`, depth hold off, seeds `seed` and `seed + 1`, the first
/// identifies, the second validates); (b) for the first pair of each seabed of the validation, the map run
/// identifies and the test run validates (straight runs: little excitation, see the numbers).
pub fn sysid_report(o: &ValidateOptions, recs: &[Recording], pairs: &[Pair], runs: &HashMap<usize, Run>) -> anyhow::Result<String> {
    let cases = sysid_cases(o, recs, pairs, runs)?;
    Ok(sysid_markdown(o, &cases))
}

/// The identifications of [`sysid_report`]: the chirp pair first, then one pair per seabed.
pub fn sysid_cases(o: &ValidateOptions, recs: &[Recording], pairs: &[Pair], runs: &HashMap<usize, Run>) -> anyhow::Result<Vec<SysIdCase>> {
    let input = if o.input == "control" { InputChoice::Control } else { InputChoice::Reference };
    let kind = if o.input == "control" { InputKind::ThrusterCommand } else { InputKind::VelocityCommand };
    let mut cases = Vec::new();
    let chirp = |seed: u64| -> anyhow::Result<Run> {
        // Depth hold off: the chirp sweeps the heave command too, so every velocity channel is
        // excited (with depth hold on, vz is noise and the fit over-uses it).
        let cfg = crate::sim::SimConfig {
            seed,
            duration: 120.0,
            input_kind: kind,
            mission: crate::sim::mission::Mission::chirp(),
            depth_hold: crate::sim::mission::DepthHold { enabled: false, ..Default::default() },
            name: Some(format!("sim-chirp-seed{seed}")),
            ..Default::default()
        };
        Ok(crate::sim::simulate(&cfg)?.run)
    };
    let (a, b) = (chirp(o.seed)?, chirp(o.seed + 1)?);
    cases.extend(identify_both("simulated chirp runs", &a.name, &b.name, None, &id_data(&a, input, o.rate_hz.unwrap_or(2.0))?, &id_data(&b, input, o.rate_hz.unwrap_or(2.0))?)?);
    let mut seen = Vec::new();
    for p in pairs {
        let s = &recs[p.test].seabed;
        if seen.contains(s) {
            continue;
        }
        seen.push(s.clone());
        let (m, t) = (&runs[&p.map], &runs[&p.test]);
        let currents = match (&recs[p.map].current, &recs[p.test].current) {
            (Some(a), Some(b)) => Some((a.clone(), b.clone())),
            _ => None,
        };
        cases.extend(identify_both(&format!("recorded runs, seabed {s}"), &m.name, &t.name, currents, &id_data(m, input, o.rate_hz.unwrap_or(2.0))?, &id_data(t, input, o.rate_hz.unwrap_or(2.0))?)?);
    }
    Ok(cases)
}

fn sysid_markdown(o: &ValidateOptions, cases: &[SysIdCase]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "## Vehicle model identification (`sdpgd validate --sysid`)\n");
    let _ = writeln!(
        s,
        "Generated by `{}` on {}, {}. {} input at {} Hz; states [x y z vx vy vz] (world NED), the measured state as the problem \
         builder makes it (dead-reckoned positions, DVL velocities). The velocities are identified in the body frame \
         (ν = R_kᵀ v with R_k from the measured roll, pitch and yaw, where the DVL measures; the position increment is turned \
         back by R_k; `estimator::sysid`, \
         \"Velocity frame\") and every fit is scored on the world states. Least squares on the one-step prediction error, then \
         simulation-error refinement with stability enforced (grey box ρ(A_v) < 1, black box ρ(A) ≤ 1 + 10⁻⁶; the black box \
         starts from the better of its least-squares estimate and the refined grey box); fit % = 100·(1 − ‖y − ŷ‖/‖y − mean y‖) \
         and RMSE (m, m/s) of the free-run simulation from the first measured state. Identification data: the first run named; \
         validation data: the second (a different run, not a split of the same one). Thesis Tables 5-1 (grey box) and 5-2 \
         (black box) have this shape. Inputs: surge, heave and yaw-rate commands (the simulator's, and the bags' `cmd_vel` \
         columns of the same names), so 18 and 72 parameters as in the thesis. The recorded runs are straight runs at a \
         constant 1 m/s command: their inputs do not excite the dynamics, which limits what any identification can learn \
         from them (the chirp runs sweep surge, heave and yaw rate from 0.02 to 0.5 Hz, depth hold off).\n",
        o.command,
        crate::accuracy::machine_description(),
        sdpgd_server::model::rfc3339(sdpgd_server::model::now_ms()),
        o.input,
        o.rate_hz.unwrap_or(2.0)
    );
    for c in cases {
        let r = &c.report;
        let _ = writeln!(
            s,
            "**{}, {} ({} parameters, {} frame, started from {})** — identification `{}`, validation `{}`; ρ(A) = {:.4}{}, {}.\n",
            c.source,
            match r.structure {
                ModelStructure::GreyBox => "grey box",
                ModelStructure::BlackBox => "black box",
            },
            r.parameters,
            match r.velocity_frame {
                sysid::VelocityFrame::World => "world",
                sysid::VelocityFrame::Body => "body",
            },
            match r.start {
                sysid::ModelStart::LeastSquares => "least squares",
                sysid::ModelStart::LeastSquaresStabilised => "least squares scaled into the stable set",
                sysid::ModelStart::StaticGain => "the static-gain model",
                sysid::ModelStart::GreyBox => "the refined grey box",
            },
            c.identification_data,
            c.validation_data,
            r.spectral_radius,
            r.velocity_spectral_radius.map(|v| format!(", ρ(A_v) = {v:.4}")).unwrap_or_default(),
            if r.stable { "stable" } else { "not stable" }
        );
        let mut notes = vec![format!(
            "Input std on the identification data (excitation): {}.",
            r.input_std
                .iter()
                .enumerate()
                .map(|(j, v)| match (o.input.as_str(), j) {
                    ("reference", 0..=2) => format!("{} {v:.3}", ["surge", "heave", "yaw rate"][j]),
                    _ => format!("input {j} {v:.3}"),
                })
                .collect::<Vec<_>>()
                .join(", ")
        )];
        if let Some((a, b)) = &c.currents {
            notes.push(format!("Water current: identification run {a}, validation run {b}{}.", if a != b { " (a model of the commands cannot know the current: expect the validation run to drift)" } else { "" }));
        }
        let _ = writeln!(s, "{}\n", notes.join(" "));
        if !r.stable {
            let _ = writeln!(
                s,
                "The identified model is not stable ({}), so its free-run simulation drifts or diverges over a long validation run: \
                 read the validation rows with that in mind.\n",
                match r.velocity_spectral_radius {
                    Some(v) => format!("ρ(A_v) = {v:.4} ≥ 1"),
                    None => format!("ρ(A) = {:.4} ≥ 1", r.spectral_radius),
                }
            );
        }
        let _ = writeln!(s, "| data | measure | {} |\n|---|---|---|---|---|---|---|---|", r.identification.channels.join(" | "));
        fit_rows(&mut s, "identification", &r.identification);
        if let Some(v) = &r.validation {
            fit_rows(&mut s, "validation", v);
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seabed_is_the_last_d_token_of_the_name() {
        assert_eq!(seabed_from_name("S0.22_D10_R0.5_D4_Test1.bag").as_deref(), Some("D4"));
        assert_eq!(seabed_from_name("S0.22_D10_R0.5_D12_Test1.bag").as_deref(), Some("D12"));
        assert_eq!(seabed_from_name("run_D7.mcap").as_deref(), Some("D7"));
        assert_eq!(seabed_from_name("Dx_D_run.bag"), None);
    }

    #[test]
    fn pairs_are_ordered_within_seabeds() {
        let r = |n: &str, s: &str| Recording { file: PathBuf::from(n), name: n.into(), seabed: s.into(), current: None };
        let recs = vec![r("a", "D0"), r("b", "D0"), r("c", "D1"), r("d", "D0"), r("e", "D2")];
        let p = pairs(&recs, &[], None);
        let names: Vec<(usize, usize)> = p.iter().map(|p| (p.map, p.test)).collect();
        assert_eq!(names, vec![(0, 1), (0, 3), (1, 0), (1, 3), (3, 0), (3, 1)]);
        assert!(pairs(&recs, &["D1".into()], None).is_empty());
        assert_eq!(pairs(&recs, &[], Some(2)).len(), 2);
    }

    #[test]
    fn manifest_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("a_D1_x.bag"), b"#ROSBAG V2.0\n").unwrap();
        std::fs::write(dir.path().join("b_D1_y.bag"), b"#ROSBAG V2.0\n").unwrap();
        // No manifest: from the names.
        let (recs, g, _) = recordings(dir.path(), None).unwrap();
        assert_eq!(g, Grouping::FileNames);
        assert_eq!(recs.iter().map(|r| r.seabed.as_str()).collect::<Vec<_>>(), vec!["D1", "D1"]);
        // Manifest with a missing file.
        let m = dir.path().join("manifest.csv");
        std::fs::write(&m, "file,seabed,current\na_D1_x.bag,S9,none\nmissing.bag,S9,none\n").unwrap();
        let e = recordings(dir.path(), None).unwrap_err().to_string();
        assert!(e.contains("line 3") && e.contains("missing.bag"), "{e}");
        std::fs::write(&m, "file,seabed\n\"a_D1_x.bag\",S9\n").unwrap();
        let (recs, g, notes) = recordings(dir.path(), None).unwrap();
        assert!(matches!(g, Grouping::Manifest(_)));
        assert_eq!(recs.len(), 1);
        assert_eq!(recs[0].seabed, "S9");
        assert!(notes[0].contains("b_D1_y.bag"), "{notes:?}");
        std::fs::write(&m, "name,seabed\nx,y\n").unwrap();
        assert!(recordings(dir.path(), None).unwrap_err().to_string().contains("no `file` column"));
    }

    #[test]
    fn range_noise_is_seeded_and_keeps_the_truth() {
        use sdpgd_server::runs::{GroundTruth, Stream};
        let ranges = Stream::new(&["beam0"], (0..2000).map(|k| k as f64 * 0.1).collect(), vec![vec![5.0]; 2000]);
        let run = Run { name: "r".into(), ranges: Some(ranges.clone()), ground_truth: Some(GroundTruth { ranges: Some(ranges), ..Default::default() }), ..Default::default() };
        let a = with_range_noise(&run, 0.5, 7).unwrap();
        let b = with_range_noise(&run, 0.5, 7).unwrap();
        let c = with_range_noise(&run, 0.5, 8).unwrap();
        assert_eq!(a.ranges, b.ranges);
        assert_ne!(a.ranges, c.ranges);
        assert_eq!(a.ground_truth, run.ground_truth);
        let v = a.ranges.as_ref().unwrap().column(0);
        let m = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt();
        assert!((m - 5.0).abs() < 0.05 && (sd - 0.5).abs() < 0.03, "mean {m} sd {sd}");
        assert_eq!(with_range_noise(&run, 0.0, 7).unwrap().ranges, run.ranges);
        assert!(with_range_noise(&run, -1.0, 7).is_err());
    }
}
