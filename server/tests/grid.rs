//! The seabed profile and grid of a run job, over real sockets (port 0): results, events, PNG.

mod common;

use std::time::Duration;

use common::*;
use common::straight::*;
use sdpgd_proto::v1 as pb;
use sdpgd_server::runs::Run;
use serde_json::{Value, json};

/// A 30 s straight run north (x) at 1 m/s, 5 m deep, over the seabed of `common::straight`;
/// `beam0` vertical, `beam1` slanted to starboard (their directions given, as an imported vehicle
/// profile gives them).
fn straight_run() -> Run {
    StraightRun { name: "grid straight".into(), slant_side: Some(1.0), ..StraightRun::default() }.build()
}

/// Cells east of the track (y in 2…5 m, where `beam1` lands) with a sounding inside.
fn cells_east_of_the_track(g: &Value) -> usize {
    let (nx, ny) = (g["nx"].as_u64().unwrap() as usize, g["ny"].as_u64().unwrap() as usize);
    let (y_min, cell) = (num(&g["y_min"]), num(&g["cell_size"]));
    (0..nx * ny)
        .filter(|c| {
            let y = y_min + ((c / nx) as f64 + 0.5) * cell;
            y > 2.0 && y < 5.0 && g["hits"][*c].as_u64() > Some(0)
        })
        .count()
}

async fn create_run(http: &str, run: &Run) -> String {
    let r = reqwest::Client::new().post(format!("{http}/runs")).json(run).send().await.unwrap();
    assert_eq!(r.status(), 201);
    r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string()
}

fn settings() -> Value {
    json!({"warm_start": {"kind": "prior_mean"}, "posterior": true})
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_run_job_with_a_grid_request_makes_the_profile_grid_and_png() {
    let s = TestServer::start(|_| {}).await;
    let run = create_run(&s.http, &straight_run()).await;
    let body = json!({"inputs": {"run": run}, "settings": settings(), "grid": {"cell_size": 1.0, "extent": [-10.0, 40.0, -10.0, 10.0]}});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(240)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (st, res) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    assert_eq!(st, 200, "{res}");

    // The profile: one sample per step, the vehicle at 5 m, the seabed z (NED, down) near the truth.
    let p = &res["profile"];
    assert!(p.is_object(), "no profile in the results: {}", res.as_object().map(|o| o.keys().cloned().collect::<Vec<_>>().join(",")).unwrap_or_default());
    let n = p["t"].as_array().unwrap().len();
    assert_eq!(n, res["times"].as_array().unwrap().len());
    assert!(n >= 50, "{n} steps");
    assert_eq!(p["position_source"], "reconstruction");
    let sz = p["seabed_z_smoothed_std"].as_array().expect("posterior std of the seabed z");
    let mut worst: f64 = 0.0;
    for k in 0..n {
        let (x, vz, z, r) = (num(&p["x"][k]), num(&p["vehicle_z"][k]), num(&p["seabed_z_smoothed"][k]), num(&p["range_smoothed"][k]));
        assert!((vz - DEPTH).abs() < 1e-6, "vehicle z {vz} at {k}");
        assert!((z - (vz + r)).abs() < 1e-9, "seabed z = vehicle z + range at {k}");
        let t = num(&p["t"][k]);
        assert!((x - SPEED * t).abs() < 0.5, "x {x} at t {t}");
        worst = worst.max((z - seabed(SPEED * t)).abs());
        assert!(num(&sz[k]).is_finite() && num(&sz[k]) >= 0.0, "std at {k}: {}", sz[k]);
    }
    assert!(worst < 0.2, "seabed z off the truth by {worst} m");

    // The grid: the soundings' box, cells under the track filled near the seabed, the rest null.
    let g = &res["grid"];
    assert!(g.is_object(), "no grid: {}", res["grid_error"]);
    let (nx, ny) = (g["nx"].as_u64().unwrap() as usize, g["ny"].as_u64().unwrap() as usize);
    let (x_min, cell) = (num(&g["x_min"]), num(&g["cell_size"]));
    assert_eq!(cell, 1.0);
    let elev = g["elevation"].as_array().unwrap();
    let unc = g["uncertainty"].as_array().unwrap();
    let hits = g["hits"].as_array().unwrap();
    assert_eq!((elev.len(), unc.len(), hits.len()), (nx * ny, nx * ny, nx * ny));
    assert_eq!((nx, ny, num(&g["x_min"]), num(&g["y_min"])), (50, 20, -10.0, -10.0));
    let (mut under, mut empty) = (0, 0);
    for j in 0..ny {
        for i in 0..nx {
            let c = j * nx + i;
            if hits[c].as_u64().unwrap() > 0 {
                under += 1;
                let xc = x_min + (i as f64 + 0.5) * cell;
                let e = num(&elev[c]);
                assert!((e - seabed(xc)).abs() < 0.3, "cell ({i}, {j}) at x {xc}: elevation {e}, seabed {}", seabed(xc));
                assert!(num(&unc[c]).is_finite(), "cell ({i}, {j}) uncertainty {}", unc[c]);
            }
            if elev[c].is_null() {
                empty += 1;
                assert!(unc[c].is_null() && hits[c] == 0);
            }
        }
    }
    assert!(under >= 50, "only {under} cells under the two beams' tracks");
    assert!(empty > 0, "cells far from the track stay empty (null)");
    // The default grids every beam at its footprint: beam1's trace 3.3 m east is filled (the
    // check above held it to the seabed there too); cells are filled only where a sounding lies.
    assert_eq!(g["soundings"], "all", "the default sounding set");
    assert!(cells_east_of_the_track(g) >= 25, "beam1's trace: {} cells", cells_east_of_the_track(g));
    assert!(g["reached"].as_u64().unwrap() as usize > nx * ny - empty, "the search radius reaches more cells than are filled");

    // The PNG: nx × ny.
    let r = reqwest::get(format!("{}/jobs/{id}/results/grid.png", s.http)).await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/png");
    let bytes = r.bytes().await.unwrap();
    let dec = png::Decoder::new(std::io::Cursor::new(bytes.to_vec()));
    let reader = dec.read_info().expect("a PNG");
    let info = reader.info();
    assert_eq!((info.width as usize, info.height as usize), (nx, ny));
    // The same bytes over gRPC.
    let mut grpc = s.grpc_client().await;
    let img = grpc.get_grid_image(pb::GetResultsRequest { job_id: id.clone() }).await.expect("GetGridImage").into_inner();
    assert_eq!(img.png, bytes.to_vec());

    // Events: profile, then grid, then completed (replayed after the end).
    let evs = read_sse(&format!("{}/jobs/{id}/events", s.http), None, Duration::from_secs(30)).await;
    let pos = |name: &str| evs.iter().position(|e| e.event == name).unwrap_or_else(|| panic!("no {name} event in {:?}", evs.iter().map(|e| &e.event).collect::<Vec<_>>()));
    let (ip, ig, ic) = (pos("profile"), pos("grid"), pos("completed"));
    let last_row = evs.iter().rposition(|e| e.event == "row_result").expect("row_result events");
    assert!(last_row < ip && ip < ig && ig < ic, "order: row_result {last_row}, profile {ip}, grid {ig}, completed {ic}");
    assert_eq!(evs[ip].data, res["profile"]);
    assert_eq!(evs[ig].data, res["grid"]);
    assert!(evs.windows(2).all(|w| w[0].id < w[1].id));
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_two_stage_variant_solves_depth_on_the_estimated_positions_and_grids_it() {
    let s = TestServer::start(|_| {}).await;
    let run = create_run(&s.http, &straight_run()).await;
    let body = json!({
        "inputs": {"run": run, "problem": {"variant": "two_stage"}},
        "settings": settings(),
        "grid": {"cell_size": 1.0, "extent": [-10.0, 40.0, -10.0, 10.0]},
    });
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(240)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (_, res) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    // Stage 1: the position rows; stage 2: the depth row, its own solution document.
    assert_eq!(res["row_names"], json!(["x", "y"]), "{}", res["row_names"]);
    let d = &res["depth_stage"];
    assert_eq!(d["predicted"][0].as_array().map(|r| r.len()), Some(1), "{d}");
    let n = res["times"].as_array().unwrap().len();
    assert_eq!(d["predicted"].as_array().unwrap().len(), n);
    assert!(d["cost"].as_f64().is_some_and(f64::is_finite));
    // The profile is made from both stages: positions from stage 1, seabed from stage 2.
    let p = &res["profile"];
    assert_eq!(p["position_source"], "reconstruction", "{p}");
    let mut worst: f64 = 0.0;
    for k in 0..n {
        let t = num(&p["t"][k]);
        assert!((num(&p["x"][k]) - SPEED * t).abs() < 0.5, "x at t {t}");
        worst = worst.max((num(&p["seabed_z_smoothed"][k]) - seabed(SPEED * t)).abs());
    }
    assert!(worst < 0.3, "seabed z off the truth by {worst} m");
    let g = &res["grid"];
    assert!(g.is_object(), "no grid: {}", res["grid_error"]);
    assert!(g["hits"].as_array().unwrap().iter().any(|h| h.as_u64() > Some(0)));
    // Every part reported progress, the depth stage last.
    let evs = read_sse(&format!("{}/jobs/{id}/events", s.http), None, Duration::from_secs(30)).await;
    let parts: Vec<&Sse> = evs.iter().filter(|e| e.event == "row_result").collect();
    assert_eq!(parts.len(), 3, "x, y, then depth");
    assert_eq!(parts[2].data["stage"], "depth");
    assert_eq!(parts[2].data["rows"], json!([2]));
    // Windows are refused for the two-stage variant, naming the field.
    let bad = json!({"inputs": {"run": run, "problem": {"variant": "two_stage"}}, "horizon": {"mode": "windows", "window": 10}});
    let (st, _, v) = submit(&s.http, "sdpgd", &bad, None).await;
    assert_eq!((st, v["field"].as_str()), (422, Some("horizon")), "{v}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_run_job_without_grid_has_a_profile_and_no_png() {
    let s = TestServer::start(|_| {}).await;
    let run = create_run(&s.http, &straight_run()).await;
    let body = json!({"inputs": {"run": run, "problem": {"max_steps": 20}}, "settings": quick_settings()});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(240)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (_, res) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    assert_eq!(res["profile"]["t"].as_array().map(|a| a.len()), Some(20), "{}", res["profile"]);
    assert!(res["profile"]["seabed_z_smoothed_std"].is_null(), "no posterior, no std");
    assert!(res.get("grid").is_none());
    let r = reqwest::get(format!("{}/jobs/{id}/results/grid.png", s.http)).await.unwrap();
    assert_eq!(r.status(), 404);
    for ext in ["tif", "asc", "xyz"] {
        let r = reqwest::get(format!("{}/jobs/{id}/results/grid.{ext}", s.http)).await.unwrap();
        assert_eq!(r.status(), 404, "grid.{ext} without a grid");
    }
    let mut grpc = s.grpc_client().await;
    let e = grpc.get_grid_image(pb::GetResultsRequest { job_id: id.clone() }).await.expect_err("no grid");
    assert_eq!(e.code(), tonic::Code::NotFound, "{e}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_grid_requests_are_refused_naming_the_field() {
    let s = TestServer::start(|_| {}).await;
    let inline = json!({"inputs": {"problem": synthetic_problem(1, 10)}, "settings": quick_settings(), "grid": {"cell_size": 1.0}});
    let (st, _, v) = submit(&s.http, "sdpgd", &inline, None).await;
    assert_eq!((st, v["field"].as_str()), (422, Some("grid")), "{v}");
    assert!(v.to_string().contains("depth row"), "{v}");
    let run = create_run(&s.http, &straight_run()).await;
    for bad in [json!(0.0), json!(-1.0), json!("big")] {
        let body = json!({"inputs": {"run": run}, "grid": {"cell_size": bad}});
        let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
        assert_eq!((st, v["field"].as_str()), (400, Some("grid.cell_size")), "{bad}: {v}");
    }
    let body = json!({"inputs": {"run": run}, "grid": {"cell_size": 1e-4, "extent": [0.0, 1000.0, 0.0, 1000.0]}});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!((st, v["field"].as_str()), (400, Some("grid.cell_size")), "{v}");
    let body = json!({"inputs": {"run": run}, "grid": {"cell_size": 1.0, "extent": [5.0, 0.0, 0.0, 1.0]}});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!((st, v["field"].as_str()), (400, Some("grid.extent")), "{v}");
    let body = json!({"inputs": {"run": run}, "grid": {"cell_size": 1.0, "soundings": "sideways"}});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!((st, v["field"].as_str()), (400, Some("grid.soundings")), "{v}");
    let body = json!({"inputs": {"run": run, "problem": {"rows": ["x", "y"]}}, "grid": {"cell_size": 1.0}});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!((st, v["field"].as_str()), (422, Some("grid")), "{v}");
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn windowed_jobs_profile_the_whole_horizon() {
    let s = TestServer::start(|_| {}).await;
    let run = create_run(&s.http, &straight_run()).await;
    let body = json!({"inputs": {"run": run}, "settings": quick_settings(), "horizon": {"mode": "windows", "window": 20}, "grid": {"cell_size": 2.0}});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(240)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (_, res) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    let p = &res["profile"];
    let n = res["times"].as_array().unwrap().len();
    assert_eq!(p["t"].as_array().map(|a| a.len()), Some(n));
    for k in 0..n {
        let (t, z) = (num(&p["t"][k]), num(&p["seabed_z_predicted"][k]));
        assert!((z - seabed(SPEED * t)).abs() < 0.3, "window-stitched seabed z {z} at t {t}");
    }
    assert!(res["grid"]["nx"].as_u64().unwrap() >= 15, "{}", res["grid"]);
    s.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn grid_exports_are_georeferenced_and_the_same_over_rest_and_grpc() {
    let s = TestServer::start(|_| {}).await;
    // A bad origin is refused naming the field.
    let mut bad = straight_run();
    bad.origin = Some(sdpgd_server::runs::GeodeticOrigin { latitude: 91.0, longitude: 0.0 });
    let r = reqwest::Client::new().post(format!("{}/runs", s.http)).json(&bad).send().await.unwrap();
    let (st, v) = (r.status().as_u16(), r.json::<Value>().await.unwrap());
    assert_eq!((st, v["field"].as_str()), (400, Some("origin.latitude")), "{v}");
    // Beam directions: one unit vector per range column, pointing down.
    for (dirs, field) in [
        (vec![[0.0, 0.0, 1.0]], "beam_directions"),
        (vec![[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]], "beam_directions[1]"),
        (vec![[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], "beam_directions[1]"),
    ] {
        let mut bad = straight_run();
        bad.beam_directions = Some(dirs);
        let r = reqwest::Client::new().post(format!("{}/runs", s.http)).json(&bad).send().await.unwrap();
        let (st, v) = (r.status().as_u16(), r.json::<Value>().await.unwrap());
        assert_eq!((st, v["field"].as_str()), (400, Some(field)), "{v}");
    }

    let mut run = straight_run();
    run.origin = Some(sdpgd_server::runs::GeodeticOrigin { latitude: 50.0, longitude: 8.5 });
    let run = create_run(&s.http, &run).await;
    let body = json!({"inputs": {"run": run}, "settings": settings(), "grid": {"cell_size": 1.0, "extent": [-10.0, 40.0, -10.0, 10.0], "soundings": "vertical"}});
    let (st, _, v) = submit(&s.http, "sdpgd", &body, None).await;
    assert_eq!(st, 201, "{v}");
    let id = v["jobID"].as_str().unwrap().to_string();
    let done = wait_terminal(&s.http, &id, Duration::from_secs(240)).await;
    assert_eq!(done["status"], "successful", "{done}");
    let (_, res) = get_json(&format!("{}/jobs/{id}/results", s.http)).await;
    let g = &res["grid"];
    // Asked for the vertical profile: the depth beam under the track only.
    assert_eq!((g["soundings"].as_str(), cells_east_of_the_track(g)), (Some("vertical"), 0), "{}", g["soundings"]);
    assert_eq!(g["origin"], json!({"latitude": 50.0, "longitude": 8.5}));
    assert_eq!(g["frame"], "ned");
    let (nx, ny) = (g["nx"].as_u64().unwrap() as usize, g["ny"].as_u64().unwrap() as usize);

    let mut grpc = s.grpc_client().await;
    for (ext, format, ctype) in [
        ("tif", pb::GridFormat::Geotiff, "image/tiff; application=geotiff"),
        ("asc", pb::GridFormat::EsriAscii, "text/plain; charset=utf-8"),
        ("xyz", pb::GridFormat::Xyz, "text/plain; charset=utf-8"),
    ] {
        let r = reqwest::get(format!("{}/jobs/{id}/results/grid.{ext}", s.http)).await.unwrap();
        assert_eq!(r.status(), 200, "grid.{ext}");
        assert_eq!(r.headers()["content-type"], ctype);
        let bytes = r.bytes().await.unwrap().to_vec();
        let e = grpc.get_grid_export(pb::GridExportRequest { job_id: id.clone(), format: format as i32 }).await.expect("GetGridExport").into_inner();
        assert_eq!((e.file_name.as_str(), e.content_type.as_str()), (format!("grid.{ext}").as_str(), ctype));
        assert_eq!(e.data, bytes, "grid.{ext}: REST and gRPC bytes differ");
        match ext {
            "tif" => {
                // Decoded: ny × nx pixels (east columns, north rows), three float32 bands;
                // the north-west filled cell's elevation is −seabed_z.
                // (by hand: the `tiff` decoder has no 3-sample MinIsBlack colour type; every
                // strip is a zlib stream of little-endian float32)
                use std::io::Read;
                use tiff::tags::Tag;
                let mut d = tiff::decoder::Decoder::new(std::io::Cursor::new(&bytes)).unwrap();
                assert_eq!(d.dimensions().unwrap(), (ny as u32, nx as u32));
                let offsets = d.get_tag_u64_vec(Tag::StripOffsets).unwrap();
                let counts = d.get_tag_u64_vec(Tag::StripByteCounts).unwrap();
                let mut raw = Vec::new();
                for (o, c) in offsets.iter().zip(&counts) {
                    flate2::read::ZlibDecoder::new(&bytes[*o as usize..(*o + *c) as usize]).read_to_end(&mut raw).unwrap();
                }
                let px: Vec<f32> = raw.chunks(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                assert_eq!(px.len(), 3 * nx * ny);
                let elev = g["elevation"].as_array().unwrap();
                for (k, chunk) in px.chunks(3).enumerate() {
                    let (r, c) = (k / ny, k % ny);
                    let cell = c * nx + (nx - 1 - r);
                    match elev[cell].as_f64() {
                        Some(z) => assert!((chunk[0] as f64 + z).abs() < 1e-5, "pixel ({r}, {c}): {} vs z {z}", chunk[0]),
                        None => assert_eq!(chunk, &[-99999.0; 3]),
                    }
                }
                let keys = d.get_tag_u16_vec(tiff::tags::Tag::from_u16_exhaustive(34735)).unwrap();
                assert!(keys.chunks(4).any(|k| k == [3072, 0, 1, 32632]), "EPSG 32632 in {keys:?}");
            }
            "asc" => assert!(String::from_utf8(bytes).unwrap().starts_with(&format!("ncols {ny}\nnrows {nx}\nxllcorner -10\nyllcorner -10\n"))),
            _ => {
                let filled = g["elevation"].as_array().unwrap().iter().filter(|v| !v.is_null()).count();
                assert_eq!(String::from_utf8(bytes).unwrap().lines().count(), filled);
            }
        }
    }
    let e = grpc.get_grid_export(pb::GridExportRequest { job_id: id.clone(), format: 0 }).await.expect_err("no format");
    assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e}");
    assert!(e.message().contains("format"), "{e}");
    let e = grpc.get_grid_export(pb::GridExportRequest { job_id: "nope".into(), format: pb::GridFormat::Geotiff as i32 }).await.expect_err("no job");
    assert_eq!(e.code(), tonic::Code::NotFound, "{e}");
    s.stop().await;
}
