//! OGC API – Processes 1.0 (OGC 18-062r2): the landing page, the conformance declaration, the
//! process descriptions (inputs and outputs with JSON Schemas), the standard execute members
//! (`response`, `outputs`) and the results shaped by them, one output at a time. Transport-free:
//! `rest` serves these documents, `ops` validates and applies the execute members.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};
use utoipa::ToSchema;

use crate::error::ApiError;
use crate::model::Link;
use crate::ops::ProcessSummary;

/// The conformance classes this service implements (OGC API – Processes – Part 1: Core 1.0).
/// Not claimed: `oas30` (the document is OpenAPI 3.1), `html` (the browser view is not the OGC
/// HTML encoding), `callback` (no subscribers).
pub const CONFORMANCE: &[&str] = &[
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/core",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/ogc-process-description",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/json",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/job-list",
    "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/dismiss",
];

/// Media type of the OpenAPI document (`service-desc` link).
pub const OPENAPI_MEDIA_TYPE: &str = "application/vnd.oai.openapi+json;version=3.1";
/// Media type of its OpenAPI 3.0 form (a second `service-desc` link, for 3.0-only clients).
pub const OPENAPI_3_0_MEDIA_TYPE: &str = "application/vnd.oai.openapi+json;version=3.0";

/// Base of the OGC exception type URIs (`type` of problem details for unknown jobs and
/// processes and for results not ready).
pub const EXCEPTION_BASE: &str = "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/";

/// The landing page (`GET /` as JSON).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LandingPage {
    pub title: String,
    pub description: String,
    /// `self`, `alternate` (the browser view), `service-desc` (the OpenAPI document),
    /// `conformance`, `processes`, `job-list`.
    pub links: Vec<Link>,
}

/// The conformance declaration (`GET /conformance`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Conformance {
    #[serde(rename = "conformsTo")]
    pub conforms_to: Vec<String>,
}

/// The landing page document.
/// The landing page; its links are absolute under `base` (`http://host:port`, from the request:
/// OGC clients such as OWSLib's `api()` follow a link's `href` as it is), or relative when the
/// request said no host.
pub fn landing_page(base: Option<&str>) -> LandingPage {
    let base = base.unwrap_or("");
    let titled = |rel: &str, href: &str, ty: &str, title: &str| {
        let mut l = Link::new(rel, &format!("{base}{href}"), Some(ty));
        l.title = Some(title.into());
        l
    };
    LandingPage {
        title: "sdpgd".into(),
        description: "SDP-GD estimation of time-varying output maps from AUV runs (OGC API – Processes 1.0), with runs and live job events.".into(),
        links: vec![
            titled("self", "/", "application/json", "this document"),
            titled("alternate", "/?f=html", "text/html", "the browser view"),
            titled("service-desc", "/openapi.json", OPENAPI_MEDIA_TYPE, "the OpenAPI document"),
            titled("service-desc", "/openapi-3.0.json", OPENAPI_3_0_MEDIA_TYPE, "the OpenAPI document as OpenAPI 3.0"),
            titled("http://www.opengis.net/def/rel/ogc/1.0/conformance", "/conformance", "application/json", "conformance classes"),
            titled("conformance", "/conformance", "application/json", "conformance classes"),
            titled("http://www.opengis.net/def/rel/ogc/1.0/processes", "/processes", "application/json", "the processes"),
            titled("http://www.opengis.net/def/rel/ogc/1.0/job-list", "/jobs", "application/json", "the jobs"),
        ],
    }
}

/// The base URL of the request, `scheme://host`, from `X-Forwarded-Proto` / `X-Forwarded-Host`
/// (a proxy in front, as deploy/nginx.conf sets them) or `Host`; `None` when there is no usable
/// host (a value with characters a host cannot have is not echoed).
pub fn request_base(headers: &axum::http::HeaderMap) -> Option<String> {
    let first = |name: &str| headers.get(name).and_then(|v| v.to_str().ok()).and_then(|v| v.split(',').next()).map(str::trim).filter(|v| !v.is_empty());
    let host = first("x-forwarded-host").or_else(|| first("host"))?;
    let host_ok = host.len() <= 255 && host.chars().all(|c| c.is_ascii_alphanumeric() || ".-:[]_".contains(c));
    let scheme = match first("x-forwarded-proto") {
        Some("https") => "https",
        _ => "http",
    };
    host_ok.then(|| format!("{scheme}://{host}"))
}

/// The conformance declaration.
pub fn conformance() -> Conformance {
    Conformance { conforms_to: CONFORMANCE.iter().map(|c| c.to_string()).collect() }
}

/// One input or output of a process description.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Parameter {
    pub title: String,
    pub description: String,
    /// Inputs only: 0 (optional) or 1.
    #[serde(rename = "minOccurs", skip_serializing_if = "Option::is_none")]
    pub min_occurs: Option<u32>,
    /// Inputs only: always 1.
    #[serde(rename = "maxOccurs", skip_serializing_if = "Option::is_none")]
    pub max_occurs: Option<u32>,
    /// JSON Schema of the value.
    #[schema(value_type = Object)]
    pub schema: Value,
}

/// A process description (OGC process description: the summary with inputs and outputs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ProcessDescription {
    #[serde(flatten)]
    pub summary: ProcessSummary,
    /// The members of the execute request's `inputs`, by id.
    pub inputs: Map<String, Value>,
    /// The members of the results document, by id (`outputs` selects among them;
    /// `GET /jobs/{jobId}/results/{outputId}` returns one).
    pub outputs: Map<String, Value>,
}

fn number_or_null() -> Value {
    json!({"type": ["number", "null"]})
}
fn series(what: &str) -> Value {
    json!({"type": "array", "description": what, "items": {"type": "array", "items": number_or_null()}})
}
fn object(what: &str) -> Value {
    json!({"type": "object", "description": what})
}

const RUN_ID_PATTERN: &str = "^[A-Za-z0-9_-]{1,64}$";

/// The outputs of a process: (id, title, JSON Schema). The result document may hold more
/// members (timings, diagnostics); these are the products.
pub fn outputs_of(process_id: &str) -> Vec<(&'static str, &'static str, Value)> {
    let estimate = |with_std: bool| {
        let mut v = vec![
            ("theta", "θ_k = vec(C_k) per step (row-major, n_T × n_θ)", series("n_T rows of n_θ numbers")),
            ("output_maps", "the output maps C_k per step (n_T × n_y × n_x)", json!({"type": "array", "items": series("n_y rows of n_x numbers")})),
            ("bias", "the output bias per row (n_y)", json!({"type": "array", "items": number_or_null()})),
            ("predicted", "the predicted outputs ŷ_k (n_T × n_y)", series("n_T rows of n_y numbers")),
            ("cost", "the MAP cost J at the estimate", number_or_null()),
        ];
        if with_std {
            v.extend([
                ("theta_std", "posterior standard deviation of θ (n_T × n_θ), null without posterior", json!({"type": ["array", "null"], "items": {"type": "array", "items": number_or_null()}})),
                ("smoothed", "the smoothed outputs (n_T × n_y)", series("n_T rows of n_y numbers")),
                ("predicted_std", "standard deviation of the predicted outputs, or null", json!({"type": ["array", "null"]})),
                ("smoothed_std", "standard deviation of the smoothed outputs, or null", json!({"type": ["array", "null"]})),
                ("profile", "the seabed profile along the track (runs with the depth row)", object("seabed profile")),
                ("grid", "the seabed grid (with `grid` in the request)", object("nx × ny cells of seabed z, NED down")),
            ]);
        }
        v
    };
    match process_id {
        "sdpgd" => estimate(true),
        "survey-grid" => vec![
            ("grid", "the survey's seabed grid over every run's soundings (nx × ny cells, NED down; only its size and placement when larger than one document: read it in tiles)", object("nx × ny cells of seabed z, NED down")),
            ("runs", "per run: its id, soundings gridded, sounding set, and the job that reconstructed it (null: this one)", json!({"type": "array", "items": {"type": "object"}})),
            ("parts", "per run: its mergeable per-cell sums on the survey's lattice (what `inputs.base` of a later job reuses)", json!({"type": "array", "items": {"type": "object"}})),
        ],
        "smoother" => estimate(false),
        "smoothing-spline" => vec![
            ("predicted", "each measurement row smoothed by the cubic smoothing spline (n_T × n_y)", series("n_T rows of n_y numbers")),
            ("predicted_std", "the spline's posterior standard deviation (n_T × n_y)", series("n_T rows of n_y numbers")),
            ("rows", "per row: λ, how it was chosen, σ and the log likelihood", json!({"type": "array", "items": {"type": "object"}})),
        ],
        _ => vec![
            ("positions", "the test run's Kalman-filtered NED positions (n × 3)", series("n rows of 3 numbers")),
            ("ranges", "the range looked up in the map at each position", json!({"type": "array", "items": number_or_null()})),
            ("filtered_map", "whether the map run's ranges were low-passed", json!({"type": "boolean"})),
        ],
    }
}

/// The description of process `id` (its summary from `ops`).
pub fn describe(summary: ProcessSummary) -> ProcessDescription {
    let id = summary.id.clone();
    let mut inputs = Map::new();
    let input = |title: &str, description: &str, schema: Value| {
        json!({"title": title, "description": description, "minOccurs": 0, "maxOccurs": 1, "schema": schema})
    };
    if id == crate::survey::PROCESS {
        let mut runs = input(
            "runs",
            "The ids of the survey's closed runs (1 to 200, distinct), gridded together on one NED origin; each is reconstructed unless `base` has it.",
            json!({"type": "array", "minItems": 1, "maxItems": crate::survey::MAX_RUNS, "uniqueItems": true, "items": {"type": "string", "pattern": RUN_ID_PATTERN}}),
        );
        runs["minOccurs"] = json!(1);
        inputs.insert("runs".into(), runs);
        inputs.insert(
            "base".into(),
            input("base", "A successful survey-grid job: its runs' parts are reused (not reconstructed) and merged with the runs named here; same grid cell size, extent and sounding set.", json!({"type": "string", "pattern": RUN_ID_PATTERN})),
        );
        inputs.insert("problem".into(), input("problem", "The problem builder's options for every run (rows, rate_hz, variant, …).", json!({"type": "object"})));
        let outputs = outputs_of(&id).into_iter().map(|(k, desc, schema)| (k.to_string(), json!({"title": k, "description": desc, "schema": schema}))).collect();
        return ProcessDescription { summary, inputs, outputs };
    }
    inputs.insert(
        "problem".into(),
        input(
            "problem",
            "Without `run`: an inline problem in the estimator's problem format (structured or reference form, docs/problem-format.md). With `run`: the problem builder's options (rows, rate_hz, variant, …). One of `problem` and `run` is required.",
            json!({"type": "object"}),
        ),
    );
    inputs.insert("run".into(), input("run", "The id of a closed run (POST /runs) to build the problem from.", json!({"type": "string", "pattern": RUN_ID_PATTERN})));
    let map_run_note = if crate::exec::is_sonar_slam(&id) { "Required with `run`: the run that makes the map." } else { "Not used by this process." };
    inputs.insert(
        "map_run".into(),
        input("map_run", &format!("The id of the run whose ranges make the sonar map. {map_run_note}"), json!({"type": "string", "pattern": RUN_ID_PATTERN})),
    );
    let outputs = outputs_of(&id)
        .into_iter()
        .map(|(k, desc, schema)| (k.to_string(), json!({"title": k, "description": desc, "schema": schema})))
        .collect();
    ProcessDescription { summary, inputs, outputs }
}

/// How the results come back (`response` of the execute request).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ResponseForm {
    /// Our result document, every member (no `response`, no `outputs`).
    Native,
    /// An object keyed by output id (`response: "document"`, or `outputs` given).
    Document,
    /// The one selected output's value itself (`response: "raw"` with one output).
    Raw,
}

/// The standard execute members of a request: how results come back and which outputs.
#[derive(Clone, Debug, PartialEq)]
pub struct ExecuteMembers {
    pub response: ResponseForm,
    /// Selected output ids (declared order); `None` = all.
    pub outputs: Option<Vec<String>>,
}

/// Read and check `response` and `outputs` of an execute request for `process_id` (the rest of
/// the body is `exec::decode_execute`'s).
pub fn execute_members(process_id: &str, body: &Value) -> Result<ExecuteMembers, ApiError> {
    let declared: Vec<&str> = outputs_of(process_id).iter().map(|o| o.0).collect();
    let outputs = match body.get("outputs") {
        None | Some(Value::Null) => None,
        Some(Value::Object(m)) => {
            for (k, v) in m {
                let field = format!("outputs.{k}");
                if !declared.contains(&k.as_str()) {
                    return Err(ApiError::invalid(field, format!("not an output of process {process_id}; its outputs are {}", declared.join(", "))));
                }
                check_output_spec(v, &field)?;
            }
            Some(declared.iter().filter(|d| m.contains_key(**d)).map(|d| d.to_string()).collect::<Vec<_>>())
        }
        Some(_) => return Err(ApiError::invalid("outputs", "must be an object: output id → {format, transmissionMode}")),
    };
    let response = match body.get("response") {
        None | Some(Value::Null) => if outputs.is_some() { ResponseForm::Document } else { ResponseForm::Native },
        Some(Value::String(s)) if s == "document" => ResponseForm::Document,
        Some(Value::String(s)) if s == "raw" => {
            if outputs.as_ref().map(Vec::len) != Some(1) {
                return Err(ApiError::invalid("response", "`raw` returns one output's value: select exactly one in `outputs`"));
            }
            ResponseForm::Raw
        }
        Some(_) => return Err(ApiError::invalid("response", "must be \"document\" or \"raw\"")),
    };
    Ok(ExecuteMembers { response, outputs })
}

/// One entry of `outputs`: `{}` or `{format: {mediaType: "application/json"}, transmissionMode: "value"}`.
fn check_output_spec(v: &Value, field: &str) -> Result<(), ApiError> {
    let m = v.as_object().ok_or_else(|| ApiError::invalid(field, "must be an object ({format, transmissionMode}, both optional)"))?;
    for (k, x) in m {
        match k.as_str() {
            "transmissionMode" => match x.as_str() {
                Some("value") => {}
                Some("reference") => {
                    return Err(ApiError::unprocessable(format!("{field}.transmissionMode"), "outputs are returned by value only"));
                }
                _ => return Err(ApiError::invalid(format!("{field}.transmissionMode"), "must be \"value\" or \"reference\"")),
            },
            "format" => {
                let ok = x.as_object().is_some_and(|f| {
                    f.iter().all(|(fk, fv)| match fk.as_str() {
                        "mediaType" => fv.as_str().is_some_and(|t| t == "application/json"),
                        "encoding" | "schema" => true,
                        _ => false,
                    })
                });
                if !ok {
                    return Err(ApiError::invalid(format!("{field}.format"), "outputs are JSON: the format is {\"mediaType\": \"application/json\"}"));
                }
            }
            other => return Err(ApiError::invalid(format!("{field}.{other}"), "unknown member; expected format or transmissionMode")),
        }
    }
    Ok(())
}

/// The results of a job as its request asked for them (`response`, `outputs`): the whole
/// document, an object of the selected outputs present, or one output's value.
pub fn shape_results(process_id: &str, request: &Value, doc: Value) -> Result<Value, ApiError> {
    let members = execute_members(process_id, request)?;
    if members.response == ResponseForm::Native {
        return Ok(doc);
    }
    let ids: Vec<String> = members.outputs.unwrap_or_else(|| outputs_of(process_id).iter().map(|o| o.0.to_string()).collect());
    if members.response == ResponseForm::Raw {
        return output_value(process_id, &doc, &ids[0]);
    }
    let mut out = Map::new();
    for id in ids {
        if let Some(v) = doc.get(&id) {
            out.insert(id, v.clone());
        }
    }
    Ok(Value::Object(out))
}

/// One output of a result document (`GET /jobs/{jobId}/results/{outputId}`).
pub fn output_value(process_id: &str, doc: &Value, output_id: &str) -> Result<Value, ApiError> {
    let declared = outputs_of(process_id);
    if !declared.iter().any(|o| o.0 == output_id) {
        return Err(ApiError::NotFound { what: "output", id: output_id.chars().take(64).collect() });
    }
    doc.get(output_id).cloned().ok_or_else(|| ApiError::NotFound { what: "output", id: output_id.to_string() })
}

/// Whether a listing of jobs filtered on `type` values includes ours (all jobs are `process`).
pub fn type_matches(types: &[String]) -> bool {
    types.is_empty() || types.iter().any(|t| t == "process")
}

/// An OGC `datetime` parameter (an instant or an interval `start/end`, either end `..` or
/// empty for open) as (created after, created before) in Unix-epoch milliseconds, both
/// exclusive bounds (the interval itself is closed).
pub fn datetime_bounds(v: &str) -> Result<(Option<i64>, Option<i64>), ApiError> {
    let bad = || ApiError::invalid("datetime", "must be an RFC 3339 instant or an interval start/end (either end `..` for open), e.g. 2026-01-01T00:00:00Z/..");
    let time = |s: &str| crate::model::parse_rfc3339(s.trim()).ok_or_else(bad);
    match v.split_once('/') {
        None => {
            let t = time(v)?;
            Ok((Some(t - 1), Some(t + 1)))
        }
        Some((a, b)) => {
            let open = |s: &str| s.trim().is_empty() || s.trim() == "..";
            let after = if open(a) { None } else { Some(time(a)? - 1) };
            let before = if open(b) { None } else { Some(time(b)? + 1) };
            if let (Some(x), Some(y)) = (after, before) {
                if x + 1 > y - 1 {
                    return Err(ApiError::invalid("datetime", "the interval's start is after its end"));
                }
            }
            Ok((after, before))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn execute_members_are_checked_and_name_the_field() {
        let m = execute_members("sdpgd", &json!({"inputs": {}})).unwrap();
        assert_eq!(m, ExecuteMembers { response: ResponseForm::Native, outputs: None });
        let m = execute_members("sdpgd", &json!({"response": "document"})).unwrap();
        assert_eq!(m.response, ResponseForm::Document);
        let m = execute_members("sdpgd", &json!({"outputs": {"smoothed": {}, "theta": {"transmissionMode": "value"}}})).unwrap();
        assert_eq!(m.outputs, Some(vec!["theta".to_string(), "smoothed".to_string()]), "declared order");
        assert_eq!(m.response, ResponseForm::Document);
        let e = execute_members("smoother", &json!({"outputs": {"grid": {}}})).unwrap_err();
        assert_eq!(e.field(), Some("outputs.grid"));
        let e = execute_members("sdpgd", &json!({"response": "raw"})).unwrap_err();
        assert_eq!(e.field(), Some("response"));
        let e = execute_members("sdpgd", &json!({"response": "inline"})).unwrap_err();
        assert_eq!(e.field(), Some("response"));
        let e = execute_members("sdpgd", &json!({"outputs": {"theta": {"format": {"mediaType": "text/csv"}}}})).unwrap_err();
        assert_eq!(e.field(), Some("outputs.theta.format"));
        let e = execute_members("sdpgd", &json!({"outputs": {"theta": {"transmissionMode": "reference"}}})).unwrap_err();
        assert_eq!(e.field(), Some("outputs.theta.transmissionMode"));
    }

    #[test]
    fn results_are_shaped_as_asked() {
        let doc = json!({"theta": [[1.0]], "predicted": [[2.0]], "timings_s": {"total": 1.0}, "method": "smoother"});
        assert_eq!(shape_results("smoother", &json!({}), doc.clone()).unwrap(), doc);
        assert_eq!(shape_results("smoother", &json!({"response": "document"}), doc.clone()).unwrap(), json!({"theta": [[1.0]], "predicted": [[2.0]]}));
        assert_eq!(shape_results("smoother", &json!({"outputs": {"predicted": {}}}), doc.clone()).unwrap(), json!({"predicted": [[2.0]]}));
        assert_eq!(shape_results("smoother", &json!({"response": "raw", "outputs": {"theta": {}}}), doc.clone()).unwrap(), json!([[1.0]]));
        assert!(matches!(output_value("smoother", &doc, "bias"), Err(ApiError::NotFound { .. })), "declared, not made");
        assert!(matches!(output_value("smoother", &doc, "nope"), Err(ApiError::NotFound { .. })));
    }

    #[test]
    fn datetime_is_an_instant_or_a_closed_interval() {
        let t = crate::model::parse_rfc3339("2026-01-01T00:00:00Z").unwrap();
        assert_eq!(datetime_bounds("2026-01-01T00:00:00Z").unwrap(), (Some(t - 1), Some(t + 1)));
        assert_eq!(datetime_bounds("2026-01-01T00:00:00Z/..").unwrap(), (Some(t - 1), None));
        assert_eq!(datetime_bounds("../2026-01-01T00:00:00Z").unwrap(), (None, Some(t + 1)));
        assert_eq!(datetime_bounds("/2026-01-01T00:00:00Z").unwrap(), (None, Some(t + 1)));
        assert_eq!(datetime_bounds("yesterday").unwrap_err().field(), Some("datetime"));
        assert_eq!(datetime_bounds("2026-01-02T00:00:00Z/2026-01-01T00:00:00Z").unwrap_err().field(), Some("datetime"));
    }
}
