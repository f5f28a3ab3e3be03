//! Schema-only types of the OpenAPI document: request members that are decoded by hand, not by
//! serde, so there is no decoded type to derive a schema from. The execute body
//! ([`ExecuteBody`]) is read by `exec::decode_execute` with `check_keys` (and its `response` and
//! `outputs` by `ogc::execute_members`); the estimator's enums (`ModelStructure`,
//! `VelocityFrame`) and the sonar-SLAM settings live in a crate without utoipa. Each type here
//! mirrors exactly the members its decoder accepts; the tests below compare them with the
//! decoder (the keys it names for an unknown one, or the serde form of the mirrored type), so
//! the two cannot drift. These types are never decoded into: the `Deserialize` derive only
//! carries serde's `deny_unknown_fields` and `rename` rules to the schema.
//!
//! Every schema here admits at least what the decoder accepts (members the decoder takes as
//! absent when `null` are nullable); the decoder may refuse more (a run that must exist, a
//! `compare` entry equal to the process, `raw` with more than one output).
#![allow(dead_code)]

use std::collections::BTreeMap;

use serde::Deserialize;
use serde_json::Value;
use utoipa::ToSchema;
use utoipa::openapi::RefOr;
use utoipa::openapi::schema::{ObjectBuilder, OneOfBuilder, Ref, Schema, Type};

use crate::exec::{GridRequest, Horizon};
use crate::runs::problem::ProblemSpec;

/// The body of `POST /processes/{processId}/execution`, as `exec::decode_execute` accepts it
/// (schema only: that function decodes by hand). `inputs` takes one of three forms: an inline
/// problem, a run, or (process `survey-grid`) a survey's runs.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(description = "An execute request: what the job reads (`inputs`: an inline problem, a run, or a survey's runs) and how it is solved; every other member optional.")]
pub struct ExecuteBody {
    pub inputs: ExecuteInputs,
    /// Solver settings (`SolveSettings`; every member optional).
    #[serde(default)]
    #[schema(schema_with = solve_settings_or_null)]
    pub settings: Option<Value>,
    /// Other processes run on the same inputs for comparison (distinct, not the process itself;
    /// neither with nor for `survey-grid`).
    #[serde(default)]
    pub compare: Option<Vec<ProcessId>>,
    /// Horizon handling: `truncate` to the first `max_steps` steps, or consecutive `windows`.
    #[serde(default)]
    pub horizon: Option<Horizon>,
    /// A seabed grid from the reconstruction (run jobs with the depth row; required by
    /// `survey-grid`).
    #[serde(default)]
    pub grid: Option<GridRequest>,
    /// Settings of the sonar-SLAM processes (the pre-filter is chosen by the process id).
    #[serde(default)]
    pub baseline: Option<BaselineSettings>,
    /// OGC: `document` (an object keyed by output id) or `raw` (the one selected output's
    /// value); absent: our whole result document, or `document` when `outputs` is given.
    #[serde(default)]
    pub response: Option<ExecuteResponse>,
    /// OGC: the outputs to return, output id → how (by value, as JSON). Ids are the process's
    /// outputs (`GET /processes/{processId}`).
    #[serde(default)]
    pub outputs: Option<BTreeMap<String, OutputSelection>>,
}

fn solve_settings_or_null() -> RefOr<Schema> {
    OneOfBuilder::new().item(Ref::from_schema_name("SolveSettings")).item(ObjectBuilder::new().schema_type(Type::Null)).into()
}

/// What an execute request reads (schema only; `exec::decode_execute` and
/// `survey::decode_inputs` decode it by hand).
#[derive(Deserialize, ToSchema)]
#[serde(untagged)]
#[schema(description = "What the job reads: an inline problem (`problem`), a run (`run`, with `map_run` and the problem builder's options), or, for process `survey-grid` only, a survey's runs (`runs`).")]
pub enum ExecuteInputs {
    Inline(InlineInputs),
    Run(RunInputs),
    Survey(SurveyInputs),
}

/// An inline problem (schema only).
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(description = "An inline problem.")]
pub struct InlineInputs {
    /// The problem in the estimator's problem format (structured or reference form,
    /// docs/problem-format.md); parsed at submission, errors name its JSON path.
    #[schema(value_type = Object)]
    pub problem: Value,
}

/// A run and the problem builder's options (schema only).
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(description = "A run and the problem builder's options.")]
pub struct RunInputs {
    /// The id of a closed run (`POST /runs`).
    pub run: Identifier,
    /// The sonar-SLAM processes: the run whose ranges make the map.
    #[serde(default)]
    pub map_run: Option<Identifier>,
    /// The problem builder's options.
    #[serde(default)]
    pub problem: Option<ProblemSpec>,
}

/// A survey's runs, process `survey-grid` (schema only).
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(description = "A survey's runs (process `survey-grid`).")]
pub struct SurveyInputs {
    /// The ids of the survey's closed runs, each once.
    #[schema(min_items = 1, max_items = 200)]
    pub runs: Vec<Identifier>,
    /// A successful survey-grid job whose runs' parts are reused.
    #[serde(default)]
    pub base: Option<Identifier>,
    /// The problem builder's options for every run.
    #[serde(default)]
    pub problem: Option<ProblemSpec>,
}

/// A run or job id as the decoders check it (`exec::id_string`, `survey::decode_inputs`).
#[derive(Deserialize)]
pub struct Identifier(pub String);

/// [`Identifier`]'s pattern.
pub const IDENTIFIER_PATTERN: &str = "^[A-Za-z0-9_-]{1,64}$";

impl utoipa::PartialSchema for Identifier {
    fn schema() -> RefOr<Schema> {
        ObjectBuilder::new()
            .schema_type(Type::String)
            .pattern(Some(IDENTIFIER_PATTERN))
            .description(Some("A run or job id: 1 to 64 letters, digits, `-` or `_`."))
            .into()
    }
}

impl ToSchema for Identifier {}

/// A process id (`model::PROCESSES`).
#[derive(Deserialize, ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum ProcessId {
    Sdpgd,
    Smoother,
    SmoothingSpline,
    SonarSlam,
    SonarSlamPrefiltered,
    SurveyGrid,
}

/// OGC `response` of an execute request (`ogc::execute_members`).
#[derive(Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ExecuteResponse {
    Document,
    Raw,
}

/// How one selected output comes back (`ogc::execute_members`; both members optional).
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OutputSelection {
    #[schema(required = false)]
    pub format: OutputFormat,
    /// `value` (`reference` is refused: 422).
    #[serde(rename = "transmissionMode")]
    #[schema(required = false)]
    pub transmission_mode: TransmissionMode,
}

/// The format of a selected output: JSON.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OutputFormat {
    #[serde(rename = "mediaType")]
    #[schema(required = false)]
    pub media_type: JsonMediaType,
    #[schema(value_type = Value, required = false)]
    pub encoding: Value,
    #[schema(value_type = Value, required = false)]
    pub schema: Value,
}

/// The one media type of outputs.
#[derive(Deserialize, ToSchema)]
pub enum JsonMediaType {
    #[serde(rename = "application/json")]
    Json,
}

/// OGC transmission modes.
#[derive(Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum TransmissionMode {
    Value,
    Reference,
}

/// Settings of the sonar-SLAM baseline (`estimator::baselines::sonar_slam::SonarSlamSettings`
/// without `prefilter`, which the process id sets; every member optional).
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BaselineSettings {
    /// k nearest map points per lookup (default 1; k > 1 averages with weights 1/d).
    #[schema(minimum = 1, required = false)]
    pub neighbours: u64,
    /// Cutoff of the pre-filter, Hz (0 < cutoff < sample rate / 2; default 0.1).
    #[schema(required = false)]
    pub prefilter_cutoff_hz: f64,
    /// Sample rate of the pre-filter, Hz (default: 1 / the map run's median sample interval).
    #[serde(default)]
    pub prefilter_sample_rate_hz: Option<f64>,
    #[schema(required = false)]
    pub kalman: BaselineKalman,
}

/// The sonar-SLAM Kalman filter's noise levels (`KalmanSettings`; every member optional).
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BaselineKalman {
    /// σ_a of the constant-velocity model, m/s^{3/2} (default 0.05).
    #[schema(required = false)]
    pub acceleration_noise: f64,
    /// Per world-frame DVL velocity component, m/s (default 0.02).
    #[schema(required = false)]
    pub dvl_noise_std: f64,
    /// Of the depth measurement, m (default 0.05).
    #[schema(required = false)]
    pub depth_noise_std: f64,
    /// Of the initial position per axis, m (default 0: known exactly).
    #[schema(required = false)]
    pub initial_position_std: f64,
    /// Of the initial velocity per axis, m/s (default 1).
    #[schema(required = false)]
    pub initial_velocity_std: f64,
}

/// Which model structure to identify (`estimator::sysid::ModelStructure`): `grey_box`
/// (positions integrate velocities; A_v, B_v free) or `black_box` (A, B and C free).
#[derive(Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ModelStructure {
    GreyBox,
    BlackBox,
}

/// The frame of a vehicle model's velocity states (`estimator::sysid::VelocityFrame`): `world`
/// (default) or `body` (needs the run's attitude at every sample time).
#[derive(Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum VelocityFrame {
    World,
    Body,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::exec::decode_execute;
    use serde_json::json;

    /// A schema as JSON (inline schemas of `T`, not references).
    fn schema_of<T: ToSchema>() -> Value {
        serde_json::to_value(T::schema()).expect("schema JSON")
    }

    fn properties<T: ToSchema>() -> Vec<String> {
        let s = schema_of::<T>();
        let mut k: Vec<String> = s["properties"].as_object().unwrap_or_else(|| panic!("{} has properties: {s}", T::name())).keys().cloned().collect();
        k.sort();
        k
    }

    fn enum_values<T: ToSchema>() -> Vec<String> {
        let s = schema_of::<T>();
        let mut v: Vec<String> = s["enum"].as_array().unwrap_or_else(|| panic!("{} is an enum: {s}", T::name())).iter().map(|v| v.as_str().unwrap().to_string()).collect();
        v.sort();
        v
    }

    /// The keys the decoder accepts where `body` puts an unknown one (`zz_unknown`): the
    /// `check_keys` error names the field and lists them.
    fn accepted_keys(process: &str, body: Value, field: &str) -> Vec<String> {
        let e = decode_execute(process, &body).expect_err("an unknown key is refused");
        assert_eq!(e.field(), Some(field), "{e}");
        let text = e.to_string();
        let list = text.split("expected one of ").nth(1).unwrap_or_else(|| panic!("no key list in {text:?}"));
        let list = list.split(';').next().unwrap();
        let mut k: Vec<String> = list.split(',').map(|k| k.trim().to_string()).collect();
        k.sort();
        k
    }

    fn sorted(v: Value) -> Vec<String> {
        let mut k: Vec<String> = v.as_object().expect("object").keys().cloned().collect();
        k.sort();
        k
    }

    #[test]
    fn the_execute_schema_has_exactly_the_members_the_decoder_accepts() {
        let top = accepted_keys("sdpgd", json!({"zz_unknown": 1}), "zz_unknown");
        assert_eq!(properties::<ExecuteBody>(), top);
        let inline = accepted_keys("sdpgd", json!({"inputs": {"zz_unknown": 1}}), "inputs.zz_unknown");
        assert_eq!(properties::<InlineInputs>(), inline);
        let run = accepted_keys("sdpgd", json!({"inputs": {"run": "r1", "zz_unknown": 1}}), "inputs.zz_unknown");
        assert_eq!(properties::<RunInputs>(), run);
        let survey = accepted_keys(crate::survey::PROCESS, json!({"inputs": {"runs": ["r1"], "zz_unknown": 1}}), "inputs.zz_unknown");
        assert_eq!(properties::<SurveyInputs>(), survey);
        // Required members: what the decoder asks for when absent.
        assert_eq!(schema_of::<ExecuteBody>()["required"], json!(["inputs"]));
        assert_eq!(schema_of::<InlineInputs>()["required"], json!(["problem"]));
        assert_eq!(schema_of::<RunInputs>()["required"], json!(["run"]));
        assert_eq!(schema_of::<SurveyInputs>()["required"], json!(["runs"]));
        for schema in [schema_of::<ExecuteBody>(), schema_of::<InlineInputs>(), schema_of::<RunInputs>(), schema_of::<SurveyInputs>()] {
            assert_eq!(schema["additionalProperties"], json!(false), "{schema}");
        }
        assert_eq!(schema_of::<SurveyInputs>()["properties"]["runs"]["maxItems"], json!(crate::survey::MAX_RUNS));
    }

    #[test]
    fn the_output_selection_has_exactly_the_members_execute_members_accepts() {
        assert_eq!(properties::<OutputSelection>(), ["format", "transmissionMode"]);
        let ok = json!({"outputs": {"theta": {"format": {"mediaType": "application/json", "encoding": "utf-8", "schema": {}}, "transmissionMode": "value"}}});
        crate::ogc::execute_members("sdpgd", &ok).expect("every member of the schema is accepted");
        assert_eq!(properties::<OutputFormat>(), ["encoding", "mediaType", "schema"]);
        let e = crate::ogc::execute_members("sdpgd", &json!({"outputs": {"theta": {"zz_unknown": 1}}})).unwrap_err();
        assert_eq!(e.field(), Some("outputs.theta.zz_unknown"));
        let e = crate::ogc::execute_members("sdpgd", &json!({"outputs": {"theta": {"format": {"zz_unknown": 1}}}})).unwrap_err();
        assert_eq!(e.field(), Some("outputs.theta.format"));
        assert_eq!(enum_values::<TransmissionMode>(), ["reference", "value"]);
        assert_eq!(enum_values::<ExecuteResponse>(), ["document", "raw"]);
        for r in ["document", "raw"] {
            let body = json!({"response": r, "outputs": {"theta": {}}});
            crate::ogc::execute_members("sdpgd", &body).unwrap_or_else(|e| panic!("{r}: {e}"));
        }
    }

    /// The id pattern refuses what the decoder refuses, and admits what it admits.
    #[test]
    fn the_identifier_pattern_is_the_decoders() {
        assert_eq!(schema_of::<Identifier>()["pattern"], IDENTIFIER_PATTERN);
        let long = "a".repeat(65);
        for (id, ok) in [("r-1_A", true), ("", false), ("a.b", false), ("ü", false), (long.as_str(), false)] {
            let r = decode_execute("sdpgd", &json!({"inputs": {"run": id}}));
            assert_eq!(r.is_ok(), ok, "{id:?}: {:?}", r.err());
        }
    }

    #[test]
    fn process_ids_are_the_processes() {
        let mut p: Vec<String> = crate::model::PROCESSES.iter().map(|p| p.to_string()).collect();
        p.sort();
        assert_eq!(enum_values::<ProcessId>(), p);
    }

    #[test]
    fn the_baseline_schema_mirrors_the_sonar_slam_settings() {
        use estimator::baselines::sonar_slam::SonarSlamSettings;
        let defaults = serde_json::to_value(SonarSlamSettings::default()).unwrap();
        let mut members = sorted(defaults.clone());
        members.retain(|k| k != "prefilter");
        assert_eq!(properties::<BaselineSettings>(), members);
        assert_eq!(properties::<BaselineKalman>(), sorted(defaults["kalman"].clone()));
        let e = decode_execute("sonar-slam", &json!({"inputs": {"run": "a", "map_run": "b"}, "baseline": {"prefilter": true}})).unwrap_err();
        assert_eq!(e.field(), Some("baseline.prefilter"), "the process sets the pre-filter");
    }

    #[test]
    fn the_estimator_enums_are_mirrored() {
        use estimator::sysid::{ModelStructure as M, VelocityFrame as V};
        // Exhaustive matches: a new variant fails to compile here until it is mirrored.
        let structures = [M::GreyBox, M::BlackBox].map(|m| match m {
            M::GreyBox | M::BlackBox => serde_json::to_value(m).unwrap().as_str().unwrap().to_string(),
        });
        let mut structures = structures.to_vec();
        structures.sort();
        assert_eq!(enum_values::<ModelStructure>(), structures);
        let frames = [V::World, V::Body].map(|v| match v {
            V::World | V::Body => serde_json::to_value(v).unwrap().as_str().unwrap().to_string(),
        });
        let mut frames = frames.to_vec();
        frames.sort();
        assert_eq!(enum_values::<VelocityFrame>(), frames);
    }
}
