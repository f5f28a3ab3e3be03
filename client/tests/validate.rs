//! `sdpgd validate` and the import pieces it relies on, on the recorded thesis runs in
//! `../shared/data/thesis-runs` (skipped, with a message, when that folder is absent), through
//! the real binary: an embedded server on loopback, real jobs, real scoring.

use std::path::PathBuf;
use std::process::Command;

use sdpgd_server::runs::Run;

fn runs_dir() -> Option<PathBuf> {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    [manifest.join("../../shared/data/thesis-runs"), PathBuf::from("/work/shared/data/thesis-runs")]
        .into_iter()
        .find(|d| d.join("manifest.csv").is_file() && d.join("S0.22_D10_R0.5_D0_Test1.bag").is_file())
}

fn sdpgd(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_sdpgd")).args(args).env("OPENBLAS_NUM_THREADS", "1").output().unwrap()
}

/// Import with noise-free ranges as ground truth, plus a TUM trajectory (written here from the
/// run's own ground truth, in ENU on the bag's clock) as the positions stream.
#[test]
fn import_keeps_ground_truth_ranges_and_reads_a_tum_trajectory() {
    let Some(dir) = runs_dir() else {
        eprintln!("SKIPPED: ../shared/data/thesis-runs not found beside the checkout");
        return;
    };
    let bag = dir.join("S0.22_D10_R0.5_D0_Test1.bag");
    let tmp = tempfile::tempdir().unwrap();
    let plain = tmp.path().join("plain.json");
    let o = sdpgd(&["import", bag.to_str().unwrap(), "-o", plain.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let run: Run = serde_json::from_slice(&std::fs::read(&plain).unwrap()).unwrap();
    let gt = run.ground_truth.as_ref().unwrap();
    assert!(gt.position.is_some(), "pose_gt is the ground-truth position");
    assert!(gt.ranges.is_none(), "recorded ranges are measurements unless declared noise-free");
    let bad = sdpgd(&["import", bag.to_str().unwrap(), "-o", tmp.path().join("x.json").to_str().unwrap(), "--set", "ranges_noise_free=maybe"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("ranges_noise_free"), "{}", String::from_utf8_lossy(&bad.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let start = report["report"]["start_time"].as_f64().unwrap();

    // A TUM file from the ground truth: NED → ENU (swap x, y; negate z), stamped on the bag clock.
    let pos = gt.position.as_ref().unwrap();
    let mut tum = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for k in (0..pos.len()).step_by(4) {
        let p: Vec<f64> = pos.values[k].iter().map(|v| v.unwrap()).collect();
        tum.push_str(&format!("{:.6} {} {} {} 0 0 0 1\n", pos.t[k] + start, p[1], p[0], -p[2]));
    }
    let tum_path = tmp.path().join("slam.txt");
    std::fs::write(&tum_path, &tum).unwrap();
    let out = tmp.path().join("run.json");
    let args = ["import", bag.to_str().unwrap(), "-o", out.to_str().unwrap(), "--set", "ranges_noise_free=true", "--tum", tum_path.to_str().unwrap(), "--tum-frame", "enu"];
    let o = sdpgd(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let run: Run = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    run.validate().unwrap();
    let gt = run.ground_truth.as_ref().unwrap();
    assert_eq!(gt.ranges.as_ref(), run.ranges.as_ref(), "noise-free: the recorded ranges are the truth");
    let p = run.positions.as_ref().expect("positions from the TUM file");
    assert_eq!(p.len(), pos.len().div_ceil(4));
    for (i, k) in (0..pos.len()).step_by(4).enumerate() {
        assert!((p.t[i] - pos.t[k]).abs() < 1e-5, "time {i}: {} vs {}", p.t[i], pos.t[k]);
        for j in 0..3 {
            assert!((p.values[i][j].unwrap() - pos.values[k][j].unwrap()).abs() < 1e-9);
        }
    }
    // A trajectory on another clock (wall-clock stamps against the bag's simulated time) is
    // caught, and the frame is never guessed.
    let wall: String = tum
        .lines()
        .map(|l| match l.split_once(' ') {
            Some((t, rest)) if !l.starts_with('#') => format!("{:.6} {rest}\n", t.parse::<f64>().unwrap() + 1.7e9),
            _ => format!("{l}\n"),
        })
        .collect();
    let wall_path = tmp.path().join("wall.txt");
    std::fs::write(&wall_path, wall).unwrap();
    let o = sdpgd(&["import", bag.to_str().unwrap(), "-o", out.to_str().unwrap(), "--tum", wall_path.to_str().unwrap(), "--tum-frame", "enu"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("do not overlap"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = sdpgd(&["import", bag.to_str().unwrap(), "-o", out.to_str().unwrap(), "--tum", tum_path.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("tum-frame"), "{}", String::from_utf8_lossy(&o.stderr));
    // A bad TUM line is named.
    std::fs::write(&tum_path, format!("{}{} 1 2\n", tum, pos.t[pos.len() - 1] + start + 1.0)).unwrap();
    let o = sdpgd(&["import", bag.to_str().unwrap(), "-o", out.to_str().unwrap(), "--tum", tum_path.to_str().unwrap(), "--tum-frame", "enu"]);
    assert!(!o.status.success());
    let line = tum.lines().count() + 1;
    assert!(String::from_utf8_lossy(&o.stderr).contains(&format!("line {line}:")), "{}", String::from_utf8_lossy(&o.stderr));
}

/// One full validation case: the first D0 pair, σ = 0.1 m, SDP-GD and both sonar-SLAM
/// baselines through an embedded server, scored against ground truth, report section written.
#[test]
fn one_recorded_pair_validates_through_the_service() {
    let Some(dir) = runs_dir() else {
        eprintln!("SKIPPED: ../shared/data/thesis-runs not found beside the checkout");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let report = tmp.path().join("validation.md");
    std::fs::write(&report, "# Validation\n\n<!-- BEGIN GENERATED: accuracy -->\nother section\n<!-- END GENERATED: accuracy -->\n").unwrap();
    let o = sdpgd(&[
        "validate", "--bags", dir.to_str().unwrap(), "--seabeds", "D0", "--limit", "1", "--noise", "0.1", "--out", out.to_str().unwrap(), "--report",
        report.to_str().unwrap(), "--quiet",
    ]);
    assert!(o.status.success(), "{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("cases.json")).unwrap()).unwrap();
    assert!(v["grouping"].as_str().unwrap().contains("manifest"));
    let cases = v["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 1);
    let c = &cases[0];
    assert!(c["error"].is_null(), "{}", c["error"]);
    assert_eq!(c["seabed"], "D0");
    assert_ne!(c["map"], c["test"]);
    let score = |m: &str, k: &str| -> f64 {
        c["scores"].as_array().unwrap().iter().find(|s| s["method"] == m).unwrap_or_else(|| panic!("no {m} in {}", c["scores"]))[k]
            .as_f64()
            .unwrap_or(f64::NAN)
    };
    for m in ["sdpgd (C_k x̄_k)", "sdpgd (smoothed)", "smoothing-spline", "sonar-slam", "sonar-slam-prefiltered"] {
        for k in ["rmse_x", "rmse_y", "rmse_depth", "r2_depth"] {
            assert!(score(m, k).is_finite(), "{m} {k} not finite");
        }
    }
    // The raw noisy range at the sample times (the beam's own samples) scores about σ.
    let raw = score("raw measurement", "rmse_depth");
    assert!(raw > 0.07 && raw < 0.13, "raw measurement depth RMSE {raw}");
    // The oracle smoother (λ against the truth) is as close as the spline (no truth), to its search tolerance.
    let (spline, oracle) = (score("smoothing-spline", "rmse_depth"), score("oracle smoother (uses the truth)", "rmse_depth"));
    assert!(oracle <= 1.02 * spline && spline < raw, "oracle {oracle}, spline {spline}, raw {raw}");
    // SDP-GD's depth row: within a sensible bound of the truth (σ = 0.1 m noise, a 55 s run).
    let sd = score("sdpgd (C_k x̄_k)", "rmse_depth");
    assert!(sd < 0.5, "SDP-GD depth RMSE {sd} m");
    for f in ["cases.csv", "summary.csv", "tables.md", "rmse_depth_vs_noise_D0.png"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let text = std::fs::read_to_string(&report).unwrap();
    assert!(text.contains("<!-- BEGIN GENERATED: recorded -->") && text.contains("<!-- END GENERATED: recorded -->"));
    assert!(text.contains("other section"), "the accuracy section is left alone");
    assert!(text.contains("sonar-slam-prefiltered"));
    assert!(text.contains("### Targets (issue 16)") && text.contains("| D0 |"), "the target table");
}

/// The vehicle-model identification of `validate --sysid` on the simulated chirp runs (no
/// recordings needed): both structures stable, in the body frame, with the thesis' parameter
/// counts, and the free run of the model identified on one chirp run follows the positions of
/// the other (a different seed) about as well as it follows its own.
#[test]
fn chirp_identification_validates_on_another_run() {
    use estimator::sysid::{ModelStructure, VelocityFrame};
    use sdpgd_client::validate::{ValidateOptions, sysid_cases};
    let o = ValidateOptions::default();
    let cases = sysid_cases(&o, &[], &[], &Default::default()).unwrap();
    assert_eq!(cases.len(), 2, "grey and black box on the chirp pair");
    for c in &cases {
        let r = &c.report;
        assert_eq!(r.parameters, if r.structure == ModelStructure::GreyBox { 18 } else { 72 });
        assert_eq!(r.velocity_frame, VelocityFrame::Body);
        assert!(r.stable, "{:?} not stable: rho {}", r.structure, r.spectral_radius);
        assert!(r.input_std.iter().all(|s| *s > 0.05), "the chirp excites every input: {:?}", r.input_std);
        let (id, val) = (&r.identification, r.validation.as_ref().unwrap());
        for j in 0..2 {
            assert!(val.fit_percent[j] > 90.0, "{:?} validation position fit {:?}", r.structure, val.fit_percent);
            assert!(val.fit_percent[j] > id.fit_percent[j] - 5.0, "{:?} generalises: {:?} vs {:?}", r.structure, val.fit_percent, id.fit_percent);
        }
        for j in 3..5 {
            assert!(val.fit_percent[j] > 40.0, "{:?} validation velocity fit {:?}", r.structure, val.fit_percent);
        }
    }
}
