//! `sdpgd accuracy` on a tiny grid through a real embedded server (loopback sockets, embedded
//! store): the cases are solved and scored, the baselines (with and without the Butterworth
//! pre-filter, when the service offers it) are in every case, the output files are written,
//! and the report section has the thesis' table shape. The server requires a bearer token, which
//! the options carry.

use sdpgd_client::accuracy::{self, AccuracyOptions, Metric, ORACLE, RAW, ReportMeta, SDPGD_PREDICTED, SONAR_SLAM, SONAR_SLAM_PREFILTERED, SPLINE};
use sdpgd_client::api::Protocol;
use sdpgd_client::demo::EmbeddedServer;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tiny_grid_through_the_service_makes_the_report() {
    let server = EmbeddedServer::start_with(|c| c.auth_token = Some("grid-token".into())).await.unwrap();
    let out = tempfile::tempdir().unwrap();
    let o = AccuracyOptions {
        server: server.grpc_url.clone(),
        protocol: Protocol::Grpc,
        token: Some("grid-token".into()),
        distortions: vec![0, 2],
        noises: vec![0.5],
        inputs: vec!["reference".into(), "control".into()],
        duration: 30.0,
        seed: 5,
        out: out.path().to_path_buf(),
        ..Default::default()
    };
    let (cases, timing) = accuracy::run_accuracy_timed(&o).await.unwrap();
    server.stop().await.unwrap();
    assert_eq!(cases.len(), 4);
    assert!(timing.wall_s > 0.0 && timing.jobs_s > 0.0, "{timing:?}");
    let prefilter_offered = sdpgd_server::model::PROCESSES.contains(&SONAR_SLAM_PREFILTERED);
    for c in &cases {
        assert!(c.error.is_none(), "case D{} {} failed: {:?}", c.distortion, c.input, c.error);
        assert!(c.job_seconds.is_some_and(|s| s > 0.0));
        let sdpgd = c.method(SDPGD_PREDICTED).unwrap();
        let raw = c.method(RAW).unwrap().rmse_depth.unwrap();
        // Scored against ground truth: the raw measurement's error is the added noise, and the
        // reconstruction removes part of it.
        assert!((raw - 0.5).abs() < 0.15, "raw RMSE {raw}");
        assert!(sdpgd.rmse_depth.unwrap() < raw, "{}", accuracy::tables(&cases));
        assert!(sdpgd.rmse_x.unwrap() < 0.5 && sdpgd.rmse_y.unwrap() < 0.5);
        let ss = c.method(SONAR_SLAM).unwrap();
        assert!(ss.rmse_depth.is_some() && ss.rmse_x.is_some());
        // The smoothing spline (no truth) and the oracle (λ against the truth): the oracle is as
        // close to the truth (to its search tolerance), and both remove most of the σ = 0.5 noise.
        let spline = c.method(SPLINE).expect("smoothing-spline in every case").rmse_depth.unwrap();
        let oracle = c.method(ORACLE).expect("the oracle row in every case").rmse_depth.unwrap();
        assert!(oracle <= 1.02 * spline && spline < 0.8 * raw, "oracle {oracle}, spline {spline}, raw {raw}");
        if prefilter_offered {
            let pf = c.method(SONAR_SLAM_PREFILTERED).expect("the pre-filter variant is in every case");
            // The low-passed map removes most of the map run's noise and, with it, relief shorter
            // than about 10 m: on the unwarped D0 seabed (correlation length of metres) at σ = 0.5
            // a better reconstruction than the raw map's; on the warped D2 it smooths relief away
            // (the validation report's note on the pre-filter), so only D0 is held to it.
            assert_ne!(pf.rmse_depth, ss.rmse_depth);
            if c.distortion == 0 {
                assert!(pf.rmse_depth.unwrap() < ss.rmse_depth.unwrap(), "{}", accuracy::tables(&cases));
            }
        }
    }
    for f in ["accuracy.csv", "accuracy.json", "tables.txt", "tables.md", "rmse_vs_noise_reference.png", "r2_vs_noise_control.png", "profile_D2_s0.5_control.png"] {
        let p = out.path().join(f);
        assert!(p.metadata().map(|m| m.len() > 0).unwrap_or(false), "{} missing", p.display());
    }
    let csv = std::fs::read_to_string(out.path().join("accuracy.csv")).unwrap();
    let methods = 3 + prefilter_offered as usize + 3; // C_k x̄_k, smoothed, sonar-slam, [prefiltered], spline, oracle, raw
    assert_eq!(csv.lines().count(), 1 + 4 * methods, "{csv}");

    // The report: title once, the section, four tables of 2 distortions × methods rows and
    // 2 inputs × 1 σ columns.
    let doc = out.path().join("validation.md");
    let meta = ReportMeta { command: "sdpgd accuracy (test)".into(), machine: accuracy::machine_description(), date: "now".into(), timing, server: "embedded".into() };
    accuracy::write_report(&doc, &accuracy::report_markdown(&cases, &o, &meta)).unwrap();
    let text = std::fs::read_to_string(&doc).unwrap();
    assert!(text.starts_with("# Validation\n"));
    assert!(text.contains("<!-- BEGIN GENERATED: accuracy -->") && text.contains("<!-- END GENERATED: accuracy -->"));
    assert_eq!(text.matches("#### Table A-").count(), 4);
    assert!(text.contains("Not available here"), "the missing published numbers are said so");
    if prefilter_offered {
        assert!(text.contains("`sonar-slam-prefiltered` is the baseline with the 4th-order Butterworth"));
    }
    // The target table: one row per seabed (distortion, input) and the counts; σ = 0.5 judges
    // the σ ≥ 0.1 and σ > 0 targets, not the σ = 0 and 0.01 ones.
    let targets = accuracy::targets_markdown(&cases);
    assert!(text.contains(&targets));
    let lines: Vec<&str> = targets.lines().collect();
    assert_eq!(lines.len(), 2 + 4 + 1, "{targets}");
    for l in &lines[2..6] {
        let cells: Vec<&str> = l.split('|').map(str::trim).collect();
        assert_eq!(&cells[2..4], ["—", "—"], "{l}");
        assert!(cells[4..8].iter().all(|c| *c == "met" || c.starts_with("**not met**")), "{l}");
    }
    // The oracle is never bold.
    let table = accuracy::markdown_table(&cases, Metric::RmseDepth);
    assert!(table.lines().filter(|l| l.contains(ORACLE)).all(|l| !l.contains("**")), "{table}");
    let table = accuracy::markdown_table(&cases, Metric::RmseDepth);
    let rows: Vec<&str> = table.lines().collect();
    assert_eq!(rows.len(), 2 + 2 * methods, "{table}");
    assert!(rows[0].contains("reference σ=0.5") && rows[0].contains("control σ=0.5"));
    for r in &rows[2..] {
        assert_eq!(r.matches('|').count(), 5, "{r}");
    }
}
