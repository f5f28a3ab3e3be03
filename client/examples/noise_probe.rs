//! Issue 16 probe: how well is the depth row's measurement noise known, and what does knowing it
//! buy? For simulated cases of the accuracy grid (the same seeds as `sdpgd accuracy`), prints
//! the evidence's σ_v, a σ estimated from the redundancy of the Janus beams (beams 0 and 1 trace
//! the same seabed line, 4 m apart along the track), and the depth RMSE against the truth of the
//! smoothed reconstruction with each σ_v (and with the true σ), beside the raw measurement and
//! the oracle smoothing spline.
//!
//! `cargo run --workspace --example noise_probe -- [d=0,4,12] [s=0,0.01,0.1,0.5] [bags=DIR]`, with the
//! environment switches TOL, DIFF, MED, CUBIC, PLUS, PAIRS described in
//! docs/experiments/issue16-redundancy.md (measurements there).
use estimator::baselines::smoothing_spline;
use estimator::{Control, SolveSettings, WarmStart};
use sdpgd_client::sim::sensors::SensorParams;
use sdpgd_client::sim::seabed::SeabedParams;
use sdpgd_client::sim::{SimConfig, simulate};
use sdpgd_server::runs::problem::{BuiltProblem, ProblemSpec, build_problem};
use sdpgd_server::runs::{InputKind, Run};

fn list<T: std::str::FromStr>(args: &[String], key: &str, default: &[T]) -> Vec<T>
where
    T: Clone,
{
    args.iter()
        .find_map(|a| a.strip_prefix(key))
        .map(|v| v.split(',').filter_map(|x| x.parse().ok()).collect())
        .unwrap_or_else(|| default.to_vec())
}

fn rmse(a: &[f64], b: &[f64]) -> f64 {
    let (mut s, mut n) = (0.0, 0);
    for (x, y) in a.iter().zip(b) {
        if x.is_finite() && y.is_finite() {
            s += (x - y).powi(2);
            n += 1;
        }
    }
    (s / n as f64).sqrt()
}

/// The depth reconstruction (range, m) of a solve of `built`.
fn reconstruct(built: &BuiltProblem) -> Vec<f64> {
    let settings = SolveSettings { warm_start: WarmStart::Smoother, ..SolveSettings::default() };
    let sol = estimator::solve(&built.problem, &settings, &Control::none(), &|_| {}).expect("solve");
    let c = built.row_names.iter().position(|r| r == "depth").unwrap();
    (0..built.times.len()).map(|k| built.to_range(sol.smoothed[(k, c)]).unwrap()).collect()
}

/// σ of the range noise from the redundancy of beams `a` and `b` (their footprints on one line).
fn redundancy_sigma(built: &BuiltProblem, run: &Run, a: usize, b: usize) -> (f64, usize) {
    let ranges = run.ranges.as_ref().unwrap();
    let dirs = sdpgd_server::profile::beam_directions(run);
    let col = |c: usize| -> Vec<f64> {
        built
            .times
            .iter()
            .map(|&t| {
                let i = ranges.t.partition_point(|s| *s < t - 1e-6);
                ranges.values.get(i).and_then(|r| r[c]).filter(|_| (ranges.t[i] - t).abs() < 1e-6).unwrap_or(f64::NAN)
            })
            .collect()
    };
    let med = |r: &[f64], k: usize| -> f64 {
        let h: usize = std::env::var("MED").ok().and_then(|v| v.parse().ok()).unwrap_or(0);
        let mut w: Vec<f64> = r[k.saturating_sub(h)..(k + h + 1).min(r.len())].iter().copied().filter(|v| v.is_finite()).collect();
        if w.is_empty() || !r[k].is_finite() {
            return f64::NAN;
        }
        w.sort_by(f64::total_cmp);
        w[w.len() / 2]
    };
    let feet = |c: usize| -> Vec<[f64; 3]> {
        let r = col(c);
        (0..built.times.len())
            .map(|k| {
                let p = [built.dead_reckoned[(k, 0)], built.dead_reckoned[(k, 1)], built.dead_reckoned[(k, 2)]];
                let f = estimator::footprint::footprint(p, built.attitude[k], dirs[c].unwrap(), med(&r, k));
                let z = estimator::footprint::footprint(p, built.attitude[k], dirs[c].unwrap(), r[k]);
                [f[0], f[1], z[2]]
            })
            .collect()
    };
    let dz = |c: usize, k: usize| estimator::footprint::world_direction(built.attitude[k], dirs[c].unwrap())[2].abs();
    let (fa, fb) = (feet(a), feet(b));
    let mut z = Vec::new();
    let mut terms: Vec<(f64, Vec<(usize, f64)>)> = Vec::new();
    let mut i: usize = 0;
    for (j, q) in fb.iter().enumerate() {
        if !q[2].is_finite() {
            continue;
        }
        // the segment of a's footprint track that q projects into
        let mut found = None;
        let start = i.saturating_sub(50);
        for s in start..fa.len().saturating_sub(1) {
            let (p0, p1) = (fa[s], fa[s + 1]);
            if !(p0[2].is_finite() && p1[2].is_finite()) {
                continue;
            }
            let (ex, ey) = (p1[0] - p0[0], p1[1] - p0[1]);
            let l2 = ex * ex + ey * ey;
            if l2 <= 0.0 {
                continue;
            }
            let w = ((q[0] - p0[0]) * ex + (q[1] - p0[1]) * ey) / l2;
            if (0.0..=1.0).contains(&w) {
                let (px, py) = (p0[0] + w * ex, p0[1] + w * ey);
                let off = ((q[0] - px).powi(2) + (q[1] - py).powi(2)).sqrt();
                if off < tol() && l2.sqrt() < tol() {
                    found = Some((s, w));
                    break;
                }
            }
        }
        let Some((s, w)) = found else { continue };
        i = s;
        // linear, or Catmull-Rom through s-1..s+2 (CUBIC=1)
        let cubic = std::env::var("CUBIC").is_ok() && s >= 1 && s + 2 < fa.len() && fa[s - 1][2].is_finite() && fa[s + 2][2].is_finite();
        let lin = [(1_000_000 + j, dz(b, j)), (s, -(1.0 - w) * dz(a, s)), (s + 1, -w * dz(a, s + 1))];
        terms.push((q[2] - (1.0 - w) * fa[s][2] - w * fa[s + 1][2], lin.to_vec()));
        let (zi, var) = if cubic {
            let (w2, w3) = (w * w, w * w * w);
            let c = [-0.5 * w3 + w2 - 0.5 * w, 1.5 * w3 - 2.5 * w2 + 1.0, -1.5 * w3 + 2.0 * w2 + 0.5 * w, 0.5 * w3 - 0.5 * w2];
            let zi: f64 = (0..4).map(|m| c[m] * fa[s - 1 + m][2]).sum();
            let var: f64 = dz(b, j).powi(2) + (0..4).map(|m| c[m] * c[m] * dz(a, s - 1 + m).powi(2)).sum::<f64>();
            (zi, var)
        } else {
            ((1.0 - w) * fa[s][2] + w * fa[s + 1][2], dz(b, j).powi(2) + ((1.0 - w).powi(2)) * dz(a, s).powi(2) + w * w * dz(a, s + 1).powi(2))
        };
        z.push((q[2] - zi) / var.sqrt());
    }
    let n = z.len();
    if n < 10 {
        return (f64::NAN, n);
    }
    if std::env::var("DIFF").is_ok() {
        let mut u = Vec::new();
        for w in terms.windows(2) {
            let mut m: std::collections::BTreeMap<usize, f64> = Default::default();
            for (k, c) in &w[1].1 { *m.entry(*k).or_default() += c; }
            for (k, c) in &w[0].1 { *m.entry(*k).or_default() -= c; }
            let v: f64 = m.values().map(|c| c * c).sum();
            u.push((w[1].0 - w[0].0) / v.sqrt());
        }
        u.sort_by(f64::total_cmp);
        let med = u[u.len() / 2];
        let mut dev: Vec<f64> = u.iter().map(|x| (x - med).abs()).collect();
        dev.sort_by(f64::total_cmp);
        return (1.4826 * dev[dev.len() / 2], u.len());
    }
    let mut v = z.clone();
    v.sort_by(f64::total_cmp);
    let med = v[n / 2];
    let mut dev: Vec<f64> = v.iter().map(|x| (x - med).abs()).collect();
    dev.sort_by(f64::total_cmp);
    (1.4826 * dev[n / 2], n)
}

/// One probe row: build, estimate, reconstruct with each σ_v, print.
fn probe(label: &str, run: &Run, sigma: f64) {
    let built = build_problem(run, &ProblemSpec::default()).expect("build");
    let truth = built.ground_truth.as_ref().unwrap().range.clone();
    let raw: Vec<f64> = built.depth_measurement.as_ref().unwrap().iter().map(|v| built.to_range(*v).unwrap()).collect();
    let choices = built.noise_choice.clone().unwrap();
    let sig = |row: &str| choices.iter().find(|c| c.row == row).unwrap().evidence.sigma_v;
    let rec_default = reconstruct(&built);
    if std::env::var("PAIRS").is_ok() {
        for a in 0..4 {
            for b in 0..4 {
                if a != b {
                    let (s, n) = redundancy_sigma(&built, run, a, b);
                    print!(" {a}{b}:{s:.3}({n})");
                }
            }
        }
        println!();
    }
    let (s01, n01) = redundancy_sigma(&built, run, 0, 1);
    let (s23, _) = redundancy_sigma(&built, run, 3, 2);
    let with_sigma = |s: f64| {
        let spec = ProblemSpec { measurement_std: Some(vec![sig("x"), sig("y"), s.max(1e-3)]), ..ProblemSpec::default() };
        let b = build_problem(run, &spec).expect("build");
        rmse(&reconstruct(&b), &truth)
    };
    let oracle = smoothing_spline::oracle(&built.times, &raw, &truth).map(|f| rmse(&f.smoothed, &truth)).unwrap_or(f64::NAN);
    println!(
        "{label} σ={sigma} | {:.4} | {:.4} ({n01}) | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4}",
        sig("depth"),
        s01,
        s23,
        rmse(&rec_default, &truth),
        with_sigma(s01),
        with_sigma(sigma),
        rmse(&raw, &truth),
        oracle
    );
}

fn tol() -> f64 {
    std::env::var("TOL").ok().and_then(|v| v.parse().ok()).unwrap_or(0.25)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    println!("case | σ_ev | σ_red01 (n) | σ_red23 | rmse default | rmse σ_red | rmse σ_true | raw | oracle");
    if let Some(bags) = args.iter().find_map(|a| a.strip_prefix("bags=")) {
        let ss: Vec<f64> = list(&args, "s=", &[0.0, 0.01, 0.1, 0.5]);
        let (recs, _, _) = sdpgd_client::validate::recordings(std::path::Path::new(bags), None).expect("recordings");
        for r in &recs {
            let mut run = sdpgd_client::validate::import_recording(r).expect("import");
            if std::env::var("PLUS").is_ok() {
                let (sa, ca) = 30f64.to_radians().sin_cos();
                run.beam_directions = Some(vec![[sa, 0.0, ca], [0.0, -sa, ca], [-sa, 0.0, ca], [0.0, sa, ca]]);
            }
            for &sigma in &ss {
                let noisy = sdpgd_client::validate::with_range_noise(&run, sigma, 1).expect("noise");
                probe(&format!("{} ({})", r.name, r.seabed), &noisy, sigma);
            }
        }
        return;
    }
    let ds: Vec<u8> = list(&args, "d=", &[0, 4, 12]);
    let ss: Vec<f64> = list(&args, "s=", &[0.0, 0.01, 0.1, 0.5]);
    for &d in &ds {
        for &sigma in &ss {
            let config = SimConfig {
                duration: 55.0,
                input_kind: InputKind::VelocityCommand,
                seabed: SeabedParams { distortion: d, seed: 1 + d as u32, ..Default::default() },
                sensors: SensorParams { range_std: sigma, ..Default::default() },
                seed: 2,
                ..Default::default()
            };
            let sim = simulate(&config).expect("simulate");
            probe(&format!("D{d}"), &sim.run, sigma);
        }
    }
}
