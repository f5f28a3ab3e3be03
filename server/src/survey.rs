//! Survey grids over many runs (process `survey-grid`, issue 13): one job reconstructs each run
//! of a survey with the `sdpgd` method — exactly as a run job with `grid` would — and grids all
//! their soundings together on one lattice (`estimator::grid::GridSums`).
//!
//! A survey is a list of run ids (`inputs.runs`); the run store has no survey tag, and a list
//! lets the same run belong to several surveys. The result keeps each run's mergeable per-cell
//! sums (`parts`), so a later job naming this one as `inputs.base` adds runs to the survey
//! without reconstructing the others: the base's parts are merged with the new runs' (the merge
//! equals gridding every sounding at once, `estimator::grid` tests). Grids larger than one
//! document (`estimator::grid::MAX_CELLS`) are served in tiles ([`tile`]).
//!
//! The runs of one survey share one NED origin and frame: their x, y are gridded as they are.
//! A run whose frame or geodetic origin differs from the base's runs' (or the first run's) is
//! refused at submission, naming it (`inputs.runs[i]`, [`check_submission`]).

use std::time::Instant;

use estimator::grid::{GridSums, Lattice, MAX_CELLS, SeabedGrid, Window};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};

use crate::error::{ApiError, decode_json};
use crate::exec::{ExecuteRequest, GridRequest, JobFailure, JobHooks, JobInputs, LoadedRuns};
use crate::profile::SoundingSet;
use crate::runs::problem::ProblemSpec;
use crate::runs::{Frame, GeodeticOrigin, Run};

/// The process id.
pub const PROCESS: &str = "survey-grid";

/// Most runs in one survey job's `inputs.runs`.
pub const MAX_RUNS: usize = 200;

/// Side of a tile in cells when the request does not say (512² cells, well inside one document).
pub const DEFAULT_TILE: usize = 512;

/// A survey job's inputs (`inputs` of the execute request).
#[derive(Clone, Debug, PartialEq)]
pub struct SurveyInputs {
    /// The runs to grid, in order; each is reconstructed unless `base` has its part.
    pub runs: Vec<String>,
    /// A successful `survey-grid` job whose per-run parts are reused: its runs join the survey.
    pub base: Option<String>,
    /// The problem builder's options, for every run reconstructed here.
    pub spec: ProblemSpec,
}

/// Decode `inputs` of a `survey-grid` request: `runs` (1 to [`MAX_RUNS`] distinct run ids),
/// optional `base` (a job id) and `problem` (the builder's options).
pub fn decode_inputs(inputs: &Map<String, Value>) -> Result<SurveyInputs, ApiError> {
    if let Some(k) = inputs.keys().find(|k| !["runs", "base", "problem"].contains(&k.as_str())) {
        let hint = if k == "run" { "; a survey takes `runs`, a list of run ids" } else { "" };
        return Err(ApiError::invalid(format!("inputs.{k}"), format!("unknown field; expected one of runs, base, problem{hint}")));
    }
    let list = match inputs.get("runs") {
        None | Some(Value::Null) => return Err(ApiError::invalid("inputs.runs", "required: the ids of the survey's runs")),
        Some(Value::Array(a)) => a,
        Some(_) => return Err(ApiError::invalid("inputs.runs", "must be an array of run ids")),
    };
    if list.is_empty() {
        return Err(ApiError::invalid("inputs.runs", "must name at least one run"));
    }
    if list.len() > MAX_RUNS {
        return Err(ApiError::invalid("inputs.runs", format!("{} runs; at most {MAX_RUNS} per job (add more with `inputs.base`)", list.len())));
    }
    let mut runs: Vec<String> = Vec::with_capacity(list.len());
    for (i, v) in list.iter().enumerate() {
        let field = format!("inputs.runs[{i}]");
        let id = id_of(v, &field, "run")?;
        if runs.contains(&id) {
            return Err(ApiError::invalid(field, format!("run `{id}` is listed twice")));
        }
        runs.push(id);
    }
    let base = match inputs.get("base") {
        None | Some(Value::Null) => None,
        Some(v) => Some(id_of(v, "inputs.base", "job")?),
    };
    let spec: ProblemSpec = match inputs.get("problem") {
        None | Some(Value::Null) => ProblemSpec::default(),
        Some(v) if v.is_object() => decode_json(v.clone(), "inputs.problem")?,
        Some(_) => return Err(ApiError::invalid("inputs.problem", "must be a JSON object (the problem builder's options)")),
    };
    Ok(SurveyInputs { runs, base, spec })
}

fn id_of(v: &Value, field: &str, what: &str) -> Result<String, ApiError> {
    match v.as_str() {
        Some(s) if !s.is_empty() && s.len() <= 64 && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') => Ok(s.to_string()),
        _ => Err(ApiError::invalid(field, format!("must be a {what} id (letters, digits, `-`, `_`; at most 64)"))),
    }
}

/// The lattice of a survey request's grid (the spec's cell size, kernel and extent corner).
pub fn lattice(g: &GridRequest) -> Result<Lattice, ApiError> {
    Lattice::of(&g.spec()).map_err(|e| ApiError::invalid(format!("grid.{}", e.field), e.reason))
}

/// One run's part of a survey: where its soundings came from and their mergeable sums.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunPart {
    pub run: String,
    /// The sounding set gridded.
    pub soundings: SoundingSet,
    pub frame: Frame,
    #[serde(default)]
    pub origin: Option<GeodeticOrigin>,
    /// The job that reconstructed it (null: this one).
    #[serde(default)]
    pub job: Option<String>,
    pub sums: GridSums,
}

/// What a survey job reads, loaded by the worker ([`load`]).
#[derive(Clone, Debug, Default)]
pub struct SurveyLoaded {
    /// The base job's id and parts (the survey so far).
    pub base: Option<(String, Vec<RunPart>)>,
    /// The runs to reconstruct here (those the base has no part of), in request order.
    pub runs: Vec<(String, Run)>,
}

/// The base job's parts from its result document.
fn base_parts(id: &str, doc: &Value) -> Result<Vec<RunPart>, String> {
    let parts = doc.get("parts").ok_or_else(|| format!("job `{id}` is not a survey-grid job (its result has no `parts`)"))?;
    serde_json::from_value(parts.clone()).map_err(|e| format!("job `{id}`'s parts do not read: {e}"))
}

/// Submission checks of a survey request (before it is queued): every run exists and is
/// closed, the base job is a successful survey-grid job on the same lattice and sounding set,
/// and every run lies on the survey's NED origin.
pub async fn check_submission(ctx: &crate::ops::Ctx, s: &SurveyInputs, req: &ExecuteRequest) -> Result<(), ApiError> {
    check_runs(ctx, s).await?;
    let base = match &s.base {
        Some(id) => Some((id.as_str(), check_base(ctx, id, req).await?)),
        None => None,
    };
    check_one_origin(ctx, s, base.as_ref().map(|(id, parts)| (*id, parts.as_slice()))).await
}

/// Every run of `inputs.runs` exists (else NOT_FOUND naming it, as an unknown `inputs.run`) and
/// is closed.
async fn check_runs(ctx: &crate::ops::Ctx, s: &SurveyInputs) -> Result<(), ApiError> {
    for (i, id) in s.runs.iter().enumerate() {
        let field = format!("inputs.runs[{i}]");
        match ctx.store.get_run(id).await? {
            None => return Err(ApiError::UnknownReference { field, what: "run", id: id.clone() }),
            Some(r) if r.status == crate::model::RunState::Open => {
                return Err(ApiError::unprocessable(field, format!("run `{id}` is still open; close it first")));
            }
            _ => {}
        }
    }
    Ok(())
}

/// `inputs.base`: a successful survey-grid job on the request's lattice and sounding set; its parts.
async fn check_base(ctx: &crate::ops::Ctx, base: &str, req: &ExecuteRequest) -> Result<Vec<RunPart>, ApiError> {
    let job = ctx.store.get_job(base).await?.ok_or_else(|| ApiError::UnknownReference { field: "inputs.base".into(), what: "job", id: base.to_string() })?;
    if job.process_id != PROCESS {
        return Err(ApiError::invalid("inputs.base", format!("job `{base}` is a `{}` job; the base must be a `{PROCESS}` job", job.process_id)));
    }
    if job.status != crate::model::JobStatus::Successful {
        return Err(ApiError::unprocessable("inputs.base", format!("job `{base}` is {}; the base must be successful", job.status.as_str())));
    }
    let doc = ctx.store.get_result(base).await?.ok_or_else(|| ApiError::Internal(format!("job {base} is successful but its result is missing")))?;
    let parts = base_parts(base, &doc).map_err(|e| ApiError::unprocessable("inputs.base", e))?;
    let g = req.grid.as_ref().ok_or_else(|| ApiError::invalid("grid", "required"))?;
    let ours = lattice(g)?;
    if let Some(p) = parts.first() {
        if let Some(e) = p.sums.lattice.mismatch(&ours) {
            return Err(ApiError::invalid(format!("grid.{}", e.field), format!("{} (base job `{base}`)", e.reason)));
        }
        if let Some(set) = g.soundings.filter(|set| *set != p.soundings) {
            return Err(ApiError::invalid(
                "grid.soundings",
                format!("`{}` differs from the base job's `{}`: one survey grids one sounding set", set_name(set), set_name(p.soundings)),
            ));
        }
    }
    Ok(parts)
}

/// Every run of `inputs.runs` on one frame and geodetic origin: the base's runs' (its parts all
/// share one, [`common_place`] held when it ran), else the first run's. A run that differs is
/// unprocessable, naming `inputs.runs[i]`: the runs could not make one grid. A run's frame and
/// origin are fixed when it is created (batches and models do not change them, ids are not
/// reused), so this holds when the job runs; [`common_place`] checks again there.
async fn check_one_origin(ctx: &crate::ops::Ctx, s: &SurveyInputs, base: Option<(&str, &[RunPart])>) -> Result<(), ApiError> {
    let mut first: Option<((Frame, Option<GeodeticOrigin>), String)> =
        base.and_then(|(id, parts)| parts.first().map(|p| ((p.frame, p.origin), format!("the base job `{id}`'s runs'"))));
    for (i, id) in s.runs.iter().enumerate() {
        let field = format!("inputs.runs[{i}]");
        let place = ctx.store.get_run_place(id).await?.ok_or_else(|| ApiError::UnknownReference { field: field.clone(), what: "run", id: id.clone() })?;
        match &first {
            None => first = Some((place, format!("run `{id}`'s"))),
            Some((reference, whose)) if !same_place(place, *reference) => {
                return Err(ApiError::unprocessable(
                    field,
                    format!(
                        "run `{id}`: its frame or geodetic origin ({}) differs from {whose} ({}); a survey grids runs of one NED origin",
                        place_name(place),
                        place_name(*reference)
                    ),
                ));
            }
            _ => {}
        }
    }
    Ok(())
}

/// Whether two runs' x, y are on one grid: the same frame and the same origin (or both none).
fn same_place(a: (Frame, Option<GeodeticOrigin>), b: (Frame, Option<GeodeticOrigin>)) -> bool {
    let same_origin = match (a.1, b.1) {
        (None, None) => true,
        (Some(a), Some(b)) => (a.latitude - b.latitude).abs() < 1e-9 && (a.longitude - b.longitude).abs() < 1e-9,
        _ => false,
    };
    a.0 == b.0 && same_origin
}

/// `ned, origin 50° 8.5°` / `ned, no origin`.
fn place_name((frame, origin): (Frame, Option<GeodeticOrigin>)) -> String {
    let frame = serde_json::to_value(frame).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default();
    match origin {
        Some(o) => format!("{frame}, origin {}° {}°", o.latitude, o.longitude),
        None => format!("{frame}, no origin"),
    }
}

fn set_name(s: SoundingSet) -> String {
    serde_json::to_value(s).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
}

/// Load a survey job's inputs: the base job's parts, and every run it has no part of (a run or
/// base deleted since submission fails the job: (code, message)).
pub async fn load(ctx: &crate::ops::Ctx, s: &SurveyInputs) -> Result<SurveyLoaded, (&'static str, String)> {
    let mut out = SurveyLoaded::default();
    if let Some(base) = &s.base {
        let doc = ctx.store.get_result(base).await.map_err(|e| ("store", e.to_string()))?.ok_or(("base_not_found", format!("base job {base} has no result any more")))?;
        out.base = Some((base.clone(), base_parts(base, &doc).map_err(|e| ("invalid_request", e))?));
    }
    let known = |id: &str| out.base.as_ref().is_some_and(|(_, p)| p.iter().any(|p| p.run == id));
    let todo: Vec<String> = s.runs.iter().filter(|id| !known(id)).cloned().collect();
    for id in todo {
        match ctx.store.get_run_data(&id).await {
            Ok(Some((_, r))) => out.runs.push((id, r)),
            Ok(None) => return Err(("run_not_found", format!("run {id} no longer exists"))),
            Err(e) => return Err(("store", e.to_string())),
        }
    }
    Ok(out)
}

/// Run a survey job: reconstruct each loaded run ([`crate::exec::run_soundings`]), keep its
/// sums, merge them with the base's, and make the result document (`runs`, `grid`, `parts`).
pub fn execute(req: &ExecuteRequest, s: &SurveyInputs, loaded: Option<&SurveyLoaded>, hooks: &JobHooks) -> Result<Value, JobFailure> {
    let loaded = loaded.ok_or_else(|| JobFailure::new("internal", "the survey's runs were not loaded"))?;
    let g = req.grid.as_ref().ok_or_else(|| JobFailure::new("invalid_request", "grid: required"))?;
    let lattice = lattice(g).map_err(|e| JobFailure::new("invalid_request", e.to_string()))?;
    let rows = if req.settings.rows == estimator::RowMode::Joint { 1 } else { s.spec.rows.len().max(1) };
    (hooks.event)("_plan", json!({"parts": loaded.runs.len() * rows}));
    let mut parts: Vec<RunPart> = match &loaded.base {
        Some((id, p)) => p.iter().cloned().map(|p| RunPart { job: p.job.clone().or_else(|| Some(id.clone())), ..p }).collect(),
        None => vec![],
    };
    let mut summaries: Vec<Value> = parts.iter().map(|p| json!({"run": p.run, "soundings": p.sums.soundings, "set": p.soundings, "job": p.job})).collect();
    for (k, (id, run)) in loaded.runs.iter().enumerate() {
        if hooks.cancel.is_cancelled() {
            return Err(JobFailure::new("cancelled", "cancelled while running"));
        }
        let started = Instant::now();
        let one = ExecuteRequest {
            process_id: "sdpgd".into(),
            inputs: JobInputs::Run { run: id.clone(), map_run: None, spec: s.spec.clone() },
            settings: req.settings.clone(),
            compare: vec![],
            horizon: req.horizon.clone(),
            grid: Some(g.clone()),
            baseline: req.baseline.clone(),
        };
        let runs = LoadedRuns { run: run.clone(), map_run: None, survey: None };
        let (soundings, set) = crate::exec::run_soundings(&one, &runs, g, hooks).map_err(|f| JobFailure::new(f.code, format!("run {id}: {}", f.message)))?;
        let part = RunPart { run: id.clone(), soundings: set, frame: run.frame, origin: run.origin, job: None, sums: GridSums::of(lattice, &soundings) };
        let summary = json!({"run": id, "soundings": part.sums.soundings, "set": set, "job": null, "seconds": started.elapsed().as_secs_f64()});
        (hooks.event)("survey_run", json!({"index": k, "of": loaded.runs.len(), "summary": summary}));
        summaries.push(summary);
        parts.push(part);
    }
    // Keep the request's order for the runs it names, after the base's others.
    let order = |run: &str| s.runs.iter().position(|r| r == run).map_or(0, |i| i + 1);
    parts.sort_by_key(|p| order(&p.run));
    summaries.sort_by_key(|v| order(v["run"].as_str().unwrap_or("")));
    let (frame, origin) = common_place(&parts)?;
    let merged = merge(&parts)?;
    let window = merged.extent(g.extent).ok_or_else(|| JobFailure::new("invalid_run", "no run of the survey gave a sounding inside a cell: nothing to grid"))?;
    let set = parts.first().map(|p| p.soundings).unwrap_or_default();
    let place = Place { frame, origin, soundings: set };
    let grid = if window.cells() <= MAX_CELLS as u64 {
        let grid = merged.window(window).map_err(|e| JobFailure::new("invalid_request", e.to_string()))?;
        let v = grid_document(&grid, &place, window, None);
        (hooks.event)("grid", v.clone());
        v
    } else {
        header(&merged, window, &place)
    };
    Ok(json!({
        "method": PROCESS,
        "runs": summaries,
        "lattice": lattice,
        "grid": grid,
        "parts": parts,
    }))
}

/// The frame and origin every part shares (the first's), or the job fails naming the run.
/// Submission refuses such runs already ([`check_one_origin`]; a run's frame and origin never
/// change); this stays as the merge's own guard (e.g. a job queued before that check existed).
fn common_place(parts: &[RunPart]) -> Result<(Frame, Option<GeodeticOrigin>), JobFailure> {
    let Some(first) = parts.first() else { return Err(JobFailure::new("invalid_request", "inputs.runs: no runs")) };
    for p in &parts[1..] {
        if !same_place((p.frame, p.origin), (first.frame, first.origin)) {
            return Err(JobFailure::new(
                "invalid_run",
                format!("run {}: its frame or geodetic origin differs from run {}'s; a survey grids runs of one NED origin", p.run, first.run),
            ));
        }
    }
    Ok((first.frame, first.origin))
}

/// Every part's sums merged.
fn merge(parts: &[RunPart]) -> Result<GridSums, JobFailure> {
    let mut merged = GridSums::new(parts[0].sums.lattice);
    for p in parts {
        merged.merge(&p.sums).map_err(|e| JobFailure::new("invalid_request", format!("run {}: grid.{}: {}", p.run, e.field, e.reason)))?;
    }
    Ok(merged)
}

/// Where the grid lies and what it is made of (members beside the layers, as a run job's grid has).
struct Place {
    frame: Frame,
    origin: Option<GeodeticOrigin>,
    soundings: SoundingSet,
}

/// A grid (the whole survey or a tile) as JSON: the layers plus `soundings`, `frame`, `origin`
/// (what the exports read), the lattice window and, for a tile, which one.
fn grid_document(grid: &SeabedGrid, place: &Place, window: Window, tile: Option<Value>) -> Value {
    let mut v = serde_json::to_value(grid).unwrap_or(Value::Null);
    if let Value::Object(o) = &mut v {
        o.insert("soundings".into(), json!(place.soundings));
        o.insert("frame".into(), json!(place.frame));
        o.insert("origin".into(), serde_json::to_value(place.origin).unwrap_or(Value::Null));
        o.insert("window".into(), json!(window));
        if let Some(t) = tile {
            o.insert("tile".into(), t);
        }
    }
    v
}

/// The grid member of a survey too large for one document: its size and placement, no layers
/// (fetch it in tiles).
fn header(merged: &GridSums, w: Window, place: &Place) -> Value {
    let cell = merged.lattice.cell_size;
    json!({
        "nx": w.nx, "ny": w.ny, "cell_size": cell,
        "x_min": merged.lattice.anchor[0] + w.i0 as f64 * cell,
        "y_min": merged.lattice.anchor[1] + w.j0 as f64 * cell,
        "window": w, "tiled": true, "max_cells": MAX_CELLS,
        "soundings": place.soundings, "frame": place.frame, "origin": place.origin,
    })
}

/// Which tile of a grid: column `col` (along x), row `row` (along y), `size` cells a side.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TileRequest {
    pub col: u32,
    pub row: u32,
    pub size: Option<u32>,
}

/// Tile (col, row) of a job's grid as a grid document (the same members as the whole grid,
/// x_min/y_min of the tile, `tile`: {col, row, size, cols, rows}). A survey-grid job's tile is
/// made from its merged parts (so grids larger than one document can be read); a run job's is
/// cut from its grid. Errors name the field (`size`, `col`, `row`).
pub fn tile(id: &str, doc: &Value, t: TileRequest) -> Result<Value, ApiError> {
    let size = t.size.unwrap_or(DEFAULT_TILE as u32) as usize;
    let max_side = (MAX_CELLS as f64).sqrt() as usize;
    if size == 0 || size > max_side {
        return Err(ApiError::invalid("size", format!("must be 1 to {max_side} cells (a tile is at most one grid document, {MAX_CELLS} cells)")));
    }
    let grid = match doc.get("grid") {
        Some(g) if g.is_object() => g,
        _ => return Err(ApiError::NotFound { what: "grid of job", id: id.to_string() }),
    };
    let whole: Window = match grid.get("window") {
        Some(w) => serde_json::from_value(w.clone()).map_err(|e| ApiError::Internal(format!("grid window: {e}")))?,
        None => Window { i0: 0, j0: 0, nx: num(grid, "nx"), ny: num(grid, "ny") },
    };
    let (cols, rows) = (whole.nx.div_ceil(size), whole.ny.div_ceil(size));
    for (field, v, n) in [("col", t.col as usize, cols), ("row", t.row as usize, rows)] {
        if v >= n {
            return Err(ApiError::invalid(field, format!("{v} is outside the grid: {cols} × {rows} tiles of {size} cells (col along x, row along y)")));
        }
    }
    let w = Window {
        i0: whole.i0 + (t.col as usize * size) as i64,
        j0: whole.j0 + (t.row as usize * size) as i64,
        nx: size.min(whole.nx - t.col as usize * size),
        ny: size.min(whole.ny - t.row as usize * size),
    };
    let info = json!({"col": t.col, "row": t.row, "size": size, "cols": cols, "rows": rows});
    let place = Place {
        frame: grid.get("frame").and_then(|f| serde_json::from_value(f.clone()).ok()).unwrap_or_default(),
        origin: grid.get("origin").and_then(|o| serde_json::from_value(o.clone()).ok()).flatten(),
        soundings: grid.get("soundings").and_then(|s| serde_json::from_value(s.clone()).ok()).unwrap_or_default(),
    };
    let g = match doc.get("parts") {
        Some(parts) => {
            let parts: Vec<RunPart> = serde_json::from_value(parts.clone()).map_err(|e| ApiError::Internal(format!("job {id}'s parts: {e}")))?;
            let merged = merge(&parts).map_err(|f| ApiError::Internal(f.message))?;
            merged.window(w).map_err(|e| ApiError::invalid("size", e.reason))?
        }
        None => cut(&SeabedGrid::from_json(grid).map_err(|e| ApiError::Internal(e.to_string()))?, w.i0 as usize, w.j0 as usize, w.nx, w.ny),
    };
    Ok(grid_document(&g, &place, w, Some(info)))
}

fn num(v: &Value, k: &str) -> usize {
    v.get(k).and_then(Value::as_u64).unwrap_or(0) as usize
}

/// Cells (i0 .. i0 + nx, j0 .. j0 + ny) of a grid.
fn cut(g: &SeabedGrid, i0: usize, j0: usize, nx: usize, ny: usize) -> SeabedGrid {
    let pick = |layer: &[f64]| -> Vec<f64> {
        (0..ny).flat_map(|r| (0..nx).map(move |c| (r, c))).map(|(r, c)| layer.get((j0 + r) * g.nx + i0 + c).copied().unwrap_or(f64::NAN)).collect()
    };
    let hits = (0..ny).flat_map(|r| (0..nx).map(move |c| (r, c))).map(|(r, c)| g.hits[(j0 + r) * g.nx + i0 + c]).collect();
    SeabedGrid {
        nx,
        ny,
        x_min: g.x_min + i0 as f64 * g.cell_size,
        y_min: g.y_min + j0 as f64 * g.cell_size,
        cell_size: g.cell_size,
        elevation: pick(&g.elevation),
        uncertainty: pick(&g.uncertainty),
        spread: if g.spread.is_empty() { vec![] } else { pick(&g.spread) },
        hits,
        reached: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn survey_inputs_are_checked_naming_the_field() {
        let m = |v: Value| v.as_object().unwrap().clone();
        let ok = decode_inputs(&m(json!({"runs": ["a", "b"], "base": "j1"}))).unwrap();
        assert_eq!((ok.runs, ok.base), (vec!["a".to_string(), "b".to_string()], Some("j1".to_string())));
        for (v, field) in [
            (json!({}), "inputs.runs"),
            (json!({"runs": []}), "inputs.runs"),
            (json!({"runs": "a"}), "inputs.runs"),
            (json!({"runs": ["a", 3]}), "inputs.runs[1]"),
            (json!({"runs": ["a", "a"]}), "inputs.runs[1]"),
            (json!({"runs": ["a"], "base": ""}), "inputs.base"),
            (json!({"runs": ["a"], "run": "a"}), "inputs.run"),
            (json!({"runs": ["a"], "problem": 1}), "inputs.problem"),
        ] {
            match decode_inputs(&m(v.clone())) {
                Err(ApiError::InvalidInput { field: f, .. }) => assert_eq!(f, field, "{v}"),
                other => panic!("{v}: {other:?}"),
            }
        }
    }

    #[test]
    fn a_tile_of_a_run_grid_is_its_cells() {
        let pts: Vec<estimator::grid::Sounding> =
            (0..400).map(|k| estimator::grid::Sounding { x: (k % 20) as f64 * 0.5, y: (k / 20) as f64 * 0.3, z: 10.0 + k as f64 * 0.01, sigma: 0.1 }).collect();
        let g = estimator::grid::grid(&pts, &estimator::grid::GridSpec { cell_size: 1.0, extent: None, gaussian_width: None, search_radius: None }).unwrap();
        let doc = json!({"grid": serde_json::to_value(&g).unwrap()});
        let t = tile("j", &doc, TileRequest { col: 1, row: 0, size: Some(4) }).unwrap();
        let tg = SeabedGrid::from_json(&t).unwrap();
        assert_eq!((tg.nx, tg.ny, tg.x_min), (4.min(g.nx - 4), 4, g.x_min + 4.0));
        assert_eq!(tg.hits[0], g.hits[4]);
        assert_eq!(t["tile"]["cols"], json!(g.nx.div_ceil(4)));
        let e = tile("j", &doc, TileRequest { col: 99, row: 0, size: Some(4) }).unwrap_err();
        assert!(matches!(e, ApiError::InvalidInput { ref field, .. } if field == "col"), "{e:?}");
        let e = tile("j", &doc, TileRequest { col: 0, row: 0, size: Some(0) }).unwrap_err();
        assert!(matches!(e, ApiError::InvalidInput { ref field, .. } if field == "size"), "{e:?}");
    }
}
