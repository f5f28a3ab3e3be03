//! Survey grids over many runs (process `survey-grid`), over real sockets: the grid of several
//! runs equals their soundings gridded once, adding a run through `inputs.base` equals a fresh
//! grid of all of them without reconstructing the base's runs, REST and gRPC agree, tiles,
//! exports, and bad input named.

mod common;

use std::time::Duration;

use common::straight::*;
use common::*;
use estimator::grid::{GridSpec, SeabedGrid, Sounding};
use sdpgd_proto::v1 as pb;
use sdpgd_server::exec::{JobHooks, LoadedRuns, decode_execute, run_soundings};
use sdpgd_server::runs::Run;
use serde_json::{Value, json};

/// A straight run north (`common::straight`, as `tests/grid.rs`'s): `beam0` vertical, `beam1`
/// 33.6° off vertical towards `side` (+1 starboard, −1 port), its ranges `offset` metres longer
/// (a seabed measured a little deeper), `dur` seconds long, no true positions.
fn line(side: f64, offset: f64, dur: f64) -> Run {
    StraightRun { name: format!("survey line {side} {offset}"), duration: dur, range_offset: offset, slant_side: Some(side), true_positions: false, ..StraightRun::default() }
        .build()
}

fn settings() -> Value {
    json!({"warm_start": {"kind": "prior_mean"}, "posterior": true})
}

const GRID: f64 = 1.0;

async fn create_run(http: &str, run: &Run) -> String {
    let r = reqwest::Client::new().post(format!("{http}/runs")).json(run).send().await.unwrap();
    let (st, v) = (r.status(), r.json::<Value>().await.unwrap());
    assert_eq!(st, 201, "{v}");
    v["id"].as_str().unwrap().to_string()
}

/// Submit a survey job, wait for it, return (job id, results).
async fn survey(http: &str, inputs: Value) -> (String, Value) {
    let body = json!({"inputs": inputs, "settings": settings(), "grid": {"cell_size": GRID}});
    let (st, _, v) = submit(http, "survey-grid", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(http, &id, Duration::from_secs(300)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (st, res) = get_json(&format!("{http}/jobs/{id}/results")).await;
    assert_eq!(st, 200, "{res}");
    (id, res)
}

/// One run's soundings computed here, in-process, as a `sdpgd` run job with the same grid
/// request computes them (the dense reference's input).
fn soundings_here(run: &Run) -> Vec<Sounding> {
    let body = json!({"inputs": {"run": "reference"}, "settings": settings(), "grid": {"cell_size": GRID}});
    let req = decode_execute("sdpgd", &body).unwrap();
    let runs = LoadedRuns { run: run.clone(), ..LoadedRuns::default() };
    let (progress, event) = (|_: &estimator::ProgressEvent| {}, |_: &str, _: Value| {});
    let hooks = JobHooks { progress: &progress, event: &event, cancel: estimator::CancelToken::new(), deadline: None };
    run_soundings(&req, &runs, req.grid.as_ref().unwrap(), &hooks).unwrap().0
}

fn same_grid(a: &SeabedGrid, b: &SeabedGrid, what: &str) {
    assert_eq!((a.nx, a.ny, &a.hits), (b.nx, b.ny, &b.hits), "{what}: shape or hits");
    assert!((a.x_min - b.x_min).abs() < 1e-9 && (a.y_min - b.y_min).abs() < 1e-9, "{what}: origin");
    for (la, lb, name) in [(&a.elevation, &b.elevation, "elevation"), (&a.uncertainty, &b.uncertainty, "uncertainty"), (&a.spread, &b.spread, "spread")] {
        for (c, (x, y)) in la.iter().zip(lb.iter()).enumerate() {
            assert!((x.is_nan() && y.is_nan()) || (x - y).abs() < 1e-9, "{what}: {name}[{c}] {x} vs {y}");
        }
    }
}

fn grid_of(res: &Value) -> SeabedGrid {
    SeabedGrid::from_json(&res["grid"]).unwrap_or_else(|e| panic!("{e}: {}", res["grid"]))
}

fn events_named(evs: &[Sse], name: &str) -> usize {
    evs.iter().filter(|e| e.event == name).count()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_survey_grid_is_its_runs_gridded_once_and_a_run_added_updates_it() {
    let s = TestServer::start(|_| {}).await;
    let runs = [line(1.0, 0.0, 30.0), line(-1.0, 0.1, 30.0), line(1.0, -0.05, 20.0)];
    let mut ids = vec![];
    for r in &runs {
        ids.push(create_run(&s.http, r).await);
    }

    // Two runs, one job: the grid equals both runs' soundings gridded once (dense reference,
    // `estimator::grid::grid` over the same extent).
    let (two, res2) = survey(&s.http, json!({"runs": [ids[0], ids[1]]})).await;
    let g2 = grid_of(&res2);
    let both: Vec<Sounding> = [soundings_here(&runs[0]), soundings_here(&runs[1])].concat();
    let extent = [g2.x_min, g2.x_min + g2.nx as f64 * GRID, g2.y_min, g2.y_min + g2.ny as f64 * GRID];
    let reference = estimator::grid::grid(&both, &GridSpec { cell_size: GRID, extent: Some(extent), gaussian_width: None, search_radius: None }).unwrap();
    same_grid(&g2, &reference, "two runs vs their soundings gridded once");
    // Both lines' slanted beams are in it: cells east and west of the track.
    let y_of = |g: &SeabedGrid, c: usize| g.y_min + ((c / g.nx) as f64 + 0.5) * GRID;
    let filled_beyond = |g: &SeabedGrid, side: f64| (0..g.nx * g.ny).filter(|c| g.hits[*c] > 0 && side * y_of(g, *c) > 2.0).count();
    assert!(filled_beyond(&g2, 1.0) >= 20 && filled_beyond(&g2, -1.0) >= 20, "east {} west {}", filled_beyond(&g2, 1.0), filled_beyond(&g2, -1.0));
    assert_eq!(res2["grid"]["soundings"], "all");
    assert_eq!(res2["runs"].as_array().unwrap().len(), 2);
    assert_eq!(res2["runs"][0]["soundings"].as_u64().unwrap() as usize + res2["runs"][1]["soundings"].as_u64().unwrap() as usize, both.iter().filter(|p| p.z.is_finite()).count());

    // A third run added to the survey: only it is reconstructed, the grid equals a fresh one of
    // all three.
    let (added, res3) = survey(&s.http, json!({"runs": [ids[2]], "base": two})).await;
    let (_, fresh) = survey(&s.http, json!({"runs": [ids[0], ids[1], ids[2]]})).await;
    same_grid(&grid_of(&res3), &grid_of(&fresh), "base + third run vs all three at once");
    let reused: Vec<&Value> = res3["runs"].as_array().unwrap().iter().filter(|r| r["job"] == json!(two)).collect();
    assert_eq!(reused.len(), 2, "the base's runs are reused: {}", res3["runs"]);
    let evs = read_sse(&format!("{}/jobs/{added}/events", s.http), None, Duration::from_secs(30)).await;
    assert_eq!(events_named(&evs, "survey_run"), 1, "only the added run is reconstructed");
    assert_eq!(events_named(&evs, "profile"), 1);

    // Exports and the image of a survey grid: the same routes as a run job's.
    let r = reqwest::get(format!("{}/jobs/{added}/results/grid.tif", s.http)).await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(&r.bytes().await.unwrap()[..2], b"II");
    let asc = reqwest::get(format!("{}/jobs/{added}/results/grid.asc", s.http)).await.unwrap().text().await.unwrap();
    let g3 = grid_of(&res3);
    assert!(asc.lines().next().is_some_and(|l| l.split_whitespace().eq(["ncols".to_string(), g3.ny.to_string()].iter().map(String::as_str))), "{}", &asc[..80.min(asc.len())]);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn rest_and_grpc_give_the_same_survey_grid_and_tiles() {
    let s = TestServer::start(|_| {}).await;
    let a = create_run(&s.http, &line(1.0, 0.0, 20.0)).await;
    let b = create_run(&s.http, &line(-1.0, 0.1, 20.0)).await;
    let (rest_id, rest) = survey(&s.http, json!({"runs": [a, b]})).await;
    let mut grpc = s.grpc_client().await;
    let body = json!({"inputs": {"runs": [a, b]}, "settings": settings(), "grid": {"cell_size": GRID}});
    let st = grpc.execute(pb::ExecuteRequest { process_id: "survey-grid".into(), request_json: body.to_string(), idempotency_key: String::new() }).await.expect("Execute").into_inner();
    let done = wait_terminal(&s.http, &st.job_id, Duration::from_secs(300)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let res = grpc.get_results(pb::GetResultsRequest { job_id: st.job_id.clone() }).await.unwrap().into_inner();
    let over_grpc: Value = serde_json::from_str(&res.results_json).unwrap();
    assert_eq!(over_grpc["grid"], rest["grid"], "the same grid over both transports");
    assert_eq!(over_grpc["parts"], rest["parts"]);

    // Tiles of 8 cells: each is the whole grid's cells there, the same over REST and gRPC.
    let g = grid_of(&rest);
    let (cols, rows) = (g.nx.div_ceil(8), g.ny.div_ceil(8));
    for (col, row) in [(0, 0), (cols - 1, rows - 1)] {
        let url = format!("{}/jobs/{rest_id}/results/grid/tiles/{col}/{row}?size=8", s.http);
        let (code, t) = get_json(&url).await;
        assert_eq!(code, 200, "{t}");
        assert_eq!((t["tile"]["cols"].as_u64(), t["tile"]["rows"].as_u64()), (Some(cols as u64), Some(rows as u64)));
        let tg = SeabedGrid::from_json(&t).unwrap();
        for r in 0..tg.ny {
            for c in 0..tg.nx {
                let (ta, wa) = (r * tg.nx + c, (row * 8 + r) * g.nx + col * 8 + c);
                assert_eq!(tg.hits[ta], g.hits[wa]);
                let (x, y) = (tg.elevation[ta], g.elevation[wa]);
                assert!((x.is_nan() && y.is_nan()) || (x - y).abs() < 1e-12, "tile ({col}, {row}) cell ({c}, {r})");
            }
        }
        let over = grpc
            .get_grid_tile(pb::GridTileRequest { job_id: rest_id.clone(), col: col as u32, row: row as u32, size: Some(8), format: pb::GridFormat::Unspecified as i32 })
            .await
            .expect("GetGridTile")
            .into_inner();
        assert_eq!(serde_json::from_slice::<Value>(&over.data).unwrap(), t);
        let tif = grpc
            .get_grid_tile(pb::GridTileRequest { job_id: rest_id.clone(), col: col as u32, row: row as u32, size: Some(8), format: pb::GridFormat::Geotiff as i32 })
            .await
            .unwrap()
            .into_inner();
        let rest_tif = reqwest::get(format!("{url}&format=tif")).await.unwrap().bytes().await.unwrap();
        assert_eq!(tif.data, rest_tif.to_vec(), "the tile's GeoTIFF over both");
    }
    // Outside the grid: named.
    let (code, v) = get_json(&format!("{}/jobs/{rest_id}/results/grid/tiles/{cols}/0?size=8", s.http)).await;
    assert_eq!((code, v["field"].as_str()), (400, Some("col")), "{v}");
    let e = grpc.get_grid_tile(pb::GridTileRequest { job_id: rest_id.clone(), col: 0, row: 0, size: Some(0), format: 0 }).await.unwrap_err();
    assert_eq!((e.code(), e.metadata().get("x-field").and_then(|v| v.to_str().ok())), (tonic::Code::InvalidArgument, Some("size")));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_survey_requests_are_refused_naming_the_field() {
    let s = TestServer::start(|_| {}).await;
    let a = create_run(&s.http, &line(1.0, 0.0, 10.0)).await;
    let (base, _) = survey(&s.http, json!({"runs": [a]})).await;
    let mut grpc = s.grpc_client().await;
    for (body, code, field) in [
        (json!({"inputs": {"runs": []}, "grid": {"cell_size": 1.0}}), 400, "inputs.runs"),
        (json!({"inputs": {"runs": [a, "nope"]}, "grid": {"cell_size": 1.0}}), 400, "inputs.runs[1]"),
        (json!({"inputs": {"runs": [a, a]}, "grid": {"cell_size": 1.0}}), 400, "inputs.runs[1]"),
        (json!({"inputs": {"run": a}, "grid": {"cell_size": 1.0}}), 400, "inputs.run"),
        (json!({"inputs": {"runs": [a]}}), 400, "grid"),
        (json!({"inputs": {"runs": [a]}, "grid": {"cell_size": -1.0}}), 400, "grid.cell_size"),
        (json!({"inputs": {"runs": [a], "base": base}, "grid": {"cell_size": 2.0}}), 400, "grid.cell_size"),
        (json!({"inputs": {"runs": [a], "base": base}, "grid": {"cell_size": 1.0, "extent": [-10.0, 40.0, -10.0, 10.0]}}), 400, "grid.extent"),
        (json!({"inputs": {"runs": [a], "base": base}, "grid": {"cell_size": 1.0, "soundings": "vertical"}}), 400, "grid.soundings"),
        (json!({"inputs": {"runs": [a], "base": "nojob"}, "grid": {"cell_size": 1.0}}), 400, "inputs.base"),
        (json!({"inputs": {"runs": [a]}, "grid": {"cell_size": 1.0}, "compare": ["smoother"]}), 400, "compare[0]"),
    ] {
        let (st, _, v) = submit(&s.http, "survey-grid", &body, None).await;
        assert_eq!((st, v["field"].as_str()), (code, Some(field)), "{body}: {v}");
        let e = grpc
            .execute(pb::ExecuteRequest { process_id: "survey-grid".into(), request_json: body.to_string(), idempotency_key: String::new() })
            .await
            .unwrap_err();
        // Unknown ids are NOT_FOUND over gRPC (as for `inputs.run`), the rest INVALID_ARGUMENT.
        let want = if field == "inputs.base" || v["detail"].as_str().is_some_and(|d| d.contains("not found")) { tonic::Code::NotFound } else { tonic::Code::InvalidArgument };
        assert_eq!((e.code(), e.metadata().get("x-field").and_then(|v| v.to_str().ok())), (want, Some(field)), "{body}: {e:?}");
    }
    // A run job is not a base.
    let body = json!({"inputs": {"run": a}, "settings": settings(), "grid": {"cell_size": 1.0}});
    let (_, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    let run_job = v["jobID"].as_str().unwrap().to_string();
    wait_terminal(&s.http, &run_job, Duration::from_secs(120)).await;
    let (st, _, v) = submit(&s.http, "survey-grid", &json!({"inputs": {"runs": [a], "base": run_job}, "grid": {"cell_size": 1.0}}), None).await;
    assert_eq!((st, v["field"].as_str()), (400, Some("inputs.base")), "{v}");
    // The process is listed and described.
    let (_, d) = get_json(&format!("{}/processes/survey-grid", s.http)).await;
    assert_eq!(d["inputs"]["runs"]["schema"]["type"], "array", "{d}");
    assert!(d["outputs"]["parts"].is_object(), "{d}");
    s.stop().await;
}

/// Issue 13's submission checks: an unknown run or base job is refused as process `sdpgd`
/// refuses an unknown `inputs.run` (400 `unknown_reference` naming the field over REST,
/// NOT_FOUND with `x-field` over gRPC), and runs that cannot make one grid (another frame or
/// geodetic origin than the base's runs' or the first run's) are unprocessable at submission
/// (422 / FAILED_PRECONDITION naming `inputs.runs[i]`), not a job that fails later.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn unknown_runs_and_runs_off_the_survey_origin_are_refused_at_submission() {
    use sdpgd_server::runs::{Frame, GeodeticOrigin};
    let s = TestServer::start(|_| {}).await;
    let here = GeodeticOrigin { latitude: 50.0, longitude: 8.5 };
    let placed = |frame: Frame, origin: Option<GeodeticOrigin>| Run { frame, origin, ..line(1.0, 0.0, 10.0) };
    let none = create_run(&s.http, &placed(Frame::Ned, None)).await;
    let b = create_run(&s.http, &placed(Frame::Ned, Some(here))).await;
    let c = create_run(&s.http, &placed(Frame::Ned, Some(here))).await;
    let north = create_run(&s.http, &placed(Frame::Ned, Some(GeodeticOrigin { latitude: 50.001, longitude: 8.5 }))).await;
    // (ENU: the beam directions would be FLU, so none are given.)
    let enu = create_run(&s.http, &Run { beam_directions: None, ..placed(Frame::Enu, Some(here)) }).await;
    let (base, _) = survey(&s.http, json!({"runs": [b]})).await;
    let mut grpc = s.grpc_client().await;
    let grpc_refusal = |e: tonic::Status| (e.code(), e.metadata().get("x-field").and_then(|v| v.to_str().ok()).map(str::to_string));

    // Process sdpgd's answer to an unknown run, the one to match.
    let run_job = json!({"inputs": {"run": "no-such-run"}, "settings": settings()});
    let (st, _, v) = submit(&s.http, "sdpgd", &run_job, None).await;
    assert_eq!((st, v["field"].as_str(), v["code"].as_str()), (400, Some("inputs.run"), Some("unknown_reference")), "{v}");
    let e = grpc.execute(pb::ExecuteRequest { process_id: "sdpgd".into(), request_json: run_job.to_string(), idempotency_key: String::new() }).await.unwrap_err();
    assert_eq!(grpc_refusal(e), (tonic::Code::NotFound, Some("inputs.run".to_string())));

    for (inputs, status, field, code) in [
        (json!({"runs": [b, c, "no-such-run"]}), 400, "inputs.runs[2]", "unknown_reference"),
        (json!({"runs": [c], "base": "no-such-job"}), 400, "inputs.base", "unknown_reference"),
        (json!({"runs": [b, none]}), 422, "inputs.runs[1]", "unprocessable"),
        (json!({"runs": [none, b]}), 422, "inputs.runs[1]", "unprocessable"),
        (json!({"runs": [b, c, north]}), 422, "inputs.runs[2]", "unprocessable"),
        (json!({"runs": [b, enu]}), 422, "inputs.runs[1]", "unprocessable"),
        (json!({"runs": [none], "base": base}), 422, "inputs.runs[0]", "unprocessable"),
        (json!({"runs": [c, enu], "base": base}), 422, "inputs.runs[1]", "unprocessable"),
    ] {
        let body = json!({"inputs": inputs, "settings": settings(), "grid": {"cell_size": GRID}});
        let (st, _, v) = submit(&s.http, "survey-grid", &body, None).await;
        assert_eq!((st, v["field"].as_str(), v["code"].as_str()), (status, Some(field), Some(code)), "{body}: {v}");
        if status == 422 {
            assert!(v["detail"].as_str().is_some_and(|d| d.contains("differs from") && d.contains("one NED origin")), "{v}");
        }
        let e = grpc.execute(pb::ExecuteRequest { process_id: "survey-grid".into(), request_json: body.to_string(), idempotency_key: String::new() }).await.unwrap_err();
        let want = if status == 400 { tonic::Code::NotFound } else { tonic::Code::FailedPrecondition };
        assert_eq!(grpc_refusal(e), (want, Some(field.to_string())), "{body}");
    }
    // None of them was queued: the base is the only survey job.
    let (_, list) = get_json(&format!("{}/jobs?processID=survey-grid", s.http)).await;
    assert_eq!(list["jobs"].as_array().map(Vec::len), Some(1), "{list}");

    // A run at the base's origin joins it; the grid keeps the origin.
    let (_, res) = survey(&s.http, json!({"runs": [c], "base": base})).await;
    assert_eq!(res["grid"]["origin"], json!({"latitude": 50.0, "longitude": 8.5}), "{}", res["grid"]);
    assert_eq!(res["runs"].as_array().map(Vec::len), Some(2));
    s.stop().await;
}
