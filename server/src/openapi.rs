//! The OpenAPI document: utoipa's generation from the handlers' annotations
//! ([`crate::rest::ApiDoc`]), completed with what is the same for every operation and so is
//! stated once here: the bearer security scheme (and which operations are open), errors as
//! `application/problem+json`, the 401 of every protected operation, the 400 of every operation
//! with query / header parameters or a body, the 413 of every operation with a body, and
//! parameters that are absent rather than null.

use serde_json::{Value, json};

/// Operations that need no token (`auth` in `rest::router` wraps all the others).
pub const OPEN_PATHS: &[&str] = &["/", "/conformance", "/healthz", "/readyz", "/metrics", "/openapi.json", "/openapi-3.0.json"];

/// Name of the security scheme.
pub const BEARER: &str = "bearer";

/// Complete the generated document `doc` (see the module comment).
pub fn complete(mut doc: Value) -> Value {
    let components = doc.as_object_mut().and_then(|d| d.entry("components").or_insert_with(|| json!({})).as_object_mut());
    if let Some(c) = components {
        c.insert(
            "securitySchemes".into(),
            json!({BEARER: {"type": "http", "scheme": "bearer", "description": "SDPGD_AUTH_TOKEN, when the server has one (RFC 6750; the scheme name is case-insensitive)"}}),
        );
        if let Some(schemas) = c.entry("schemas").or_insert_with(|| json!({})).as_object_mut() {
            schemas.insert("SolveSettings".into(), solve_settings_schema());
        }
    }
    let problem = |description: &str| {
        json!({"description": description, "content": {"application/problem+json": {"schema": {"$ref": "#/components/schemas/ProblemDetails"}}}})
    };
    if let Some(paths) = doc.get_mut("paths").and_then(Value::as_object_mut) {
        for (path, item) in paths.iter_mut() {
            let open = OPEN_PATHS.contains(&path.as_str());
            let Some(item) = item.as_object_mut() else { continue };
            for (method, op) in item.iter_mut() {
                if !matches!(method.as_str(), "get" | "put" | "post" | "delete" | "patch") {
                    continue;
                }
                let Some(op) = op.as_object_mut() else { continue };
                let has_body = op.contains_key("requestBody");
                // A parameter is present or absent, never JSON null.
                let mut has_input = has_body;
                for p in op.get_mut("parameters").and_then(Value::as_array_mut).into_iter().flatten() {
                    has_input |= p.get("in").and_then(Value::as_str) != Some("path");
                    if let Some(t) = p.pointer_mut("/schema/type") {
                        if let Value::Array(types) = t {
                            types.retain(|t| t != "null");
                            if let [one] = types.as_slice() {
                                *t = one.clone();
                            }
                        }
                    }
                }
                op.insert("security".into(), if open { json!([]) } else { json!([{BEARER: []}]) });
                let responses = op.entry("responses").or_insert_with(|| json!({}));
                let Some(responses) = responses.as_object_mut() else { continue };
                for (code, r) in responses.iter_mut() {
                    if code.as_str() >= "400" {
                        problem_content(r);
                    }
                }
                if !open {
                    responses.entry("401").or_insert_with(|| problem("missing or wrong bearer token (WWW-Authenticate: Bearer)"));
                }
                if has_input {
                    responses.entry("400").or_insert_with(|| problem("invalid input: the problem names the field (parameter) and the reason"));
                }
                if has_body {
                    responses.entry("413").or_insert_with(|| problem("the body is over SDPGD_MAX_BODY_BYTES"));
                }
                for (code, r) in responses.iter_mut() {
                    if r.get("description").and_then(Value::as_str).is_some_and(str::is_empty) {
                        r["description"] = json!(default_description(code));
                    }
                }
            }
        }
    }
    nullable_as_any_of(&mut doc);
    doc
}

/// Keywords that describe a whole schema (annotations): they stay beside the `anyOf` that
/// [`nullable_as_any_of`] makes, every other keyword moves into its non-null branch.
const ANNOTATIONS: &[&str] = &["description", "title", "default", "examples", "example", "deprecated", "readOnly", "writeOnly"];

/// Every nullable schema of the document in one form, `anyOf` of the schema and
/// `{"type": "null"}`: `{"type": ["number", "null"], "format": "double", "description": d}` →
/// `{"description": d, "anyOf": [{"type": "number", "format": "double"}, {"type": "null"}]}`
/// (the same instances, JSON Schema 2020-12 §10.2.1.2). utoipa writes a `type` list for every
/// `Option<T>` field; schemathesis 4.3.2's coverage phase crashes on a list `type` beside only
/// `format` (`TypeError: unhashable type: 'list'`, schemathesis#3194, fixed upstream in 4.3.10),
/// and generated clients handle the `anyOf` form at least as well. Example values (`default`,
/// `example(s)`, `enum`, `const`) are data, not schemas, and are not walked.
fn nullable_as_any_of(v: &mut Value) {
    match v {
        Value::Array(items) => items.iter_mut().for_each(nullable_as_any_of),
        Value::Object(o) => {
            for (k, x) in o.iter_mut() {
                if !matches!(k.as_str(), "default" | "example" | "examples" | "enum" | "const") {
                    nullable_as_any_of(x);
                }
            }
            let Some(Value::Array(types)) = o.get("type") else { return };
            let rest: Vec<Value> = types.iter().filter(|t| *t != "null").cloned().collect();
            if rest.len() == types.len() || rest.is_empty() {
                return;
            }
            let mut branch = serde_json::Map::new();
            for (k, x) in std::mem::take(o) {
                if ANNOTATIONS.contains(&k.as_str()) || k.starts_with("x-") {
                    o.insert(k, x);
                } else {
                    branch.insert(k, x);
                }
            }
            branch.insert("type".into(), if let [one] = rest.as_slice() { one.clone() } else { Value::Array(rest) });
            o.insert("anyOf".into(), json!([branch, {"type": "null"}]));
        }
        _ => {}
    }
}

/// The document as OpenAPI 3.0.3, for clients that read only 3.0: OWSLib's `api()` follows only a
/// `service-desc` link of type `application/vnd.oai.openapi+json;version=3.0`. The 3.1
/// constructs utoipa writes are rewritten to their 3.0 forms, everywhere in the document: a
/// `type` list with `"null"` → the other type and `nullable: true`; `{"type": "null"}` members of
/// `oneOf` / `anyOf` → `nullable: true` beside them; `const` → a one-value `enum`; a schema's
/// `examples` list → `example` (its first); numeric `exclusiveMinimum` / `exclusiveMaximum` → the
/// bound with the boolean flag; `propertyNames`, `contentMediaType`, `contentEncoding` and the
/// license's SPDX `identifier`, which 3.0 lacks, are dropped. `tests/api` validates
/// the result with openapi-spec-validator.
pub fn to_openapi_3_0(mut doc: Value) -> Value {
    downgrade(&mut doc);
    doc["openapi"] = json!("3.0.3");
    // 3.1's SPDX `identifier` of the license has no place in 3.0 (its `name` stays).
    if let Some(license) = doc.pointer_mut("/info/license").and_then(Value::as_object_mut) {
        license.remove("identifier");
    }
    doc
}

fn downgrade(v: &mut Value) {
    match v {
        Value::Array(items) => items.iter_mut().for_each(downgrade),
        Value::Object(o) => {
            if let Some(Value::Array(types)) = o.get("type").cloned() {
                let rest: Vec<Value> = types.iter().filter(|t| *t != "null").cloned().collect();
                if rest.len() < types.len() {
                    o.insert("nullable".into(), json!(true));
                }
                match rest.as_slice() {
                    [one] => {
                        o.insert("type".into(), one.clone());
                    }
                    [] => {
                        o.remove("type");
                    }
                    _ => {
                        o.remove("type");
                        o.insert("anyOf".into(), Value::Array(rest.into_iter().map(|t| json!({"type": t})).collect()));
                    }
                }
            }
            for key in ["oneOf", "anyOf"] {
                let Some(Value::Array(members)) = o.get_mut(key) else { continue };
                let before = members.len();
                members.retain(|m| m != &json!({"type": "null"}));
                if members.len() == before {
                    continue;
                }
                let lone = match members.as_slice() {
                    [Value::Object(m)] if !m.contains_key("$ref") => Some(m.clone()),
                    _ => None,
                };
                o.insert("nullable".into(), json!(true));
                // `anyOf: [S, null]` (`complete`'s nullable form) → S's keywords beside
                // `nullable`, as 3.0 writes it; a `$ref` stays in its list (3.0 ignores a
                // `$ref`'s siblings).
                if let Some(m) = lone.filter(|m| m.keys().all(|k| !o.contains_key(k))) {
                    o.remove(key);
                    o.extend(m);
                }
            }
            // JSON Schema 2020-12 keywords 3.0's schema dialect does not have (constraints on
            // map keys and string contents; dropping them only loosens the description).
            for k in ["propertyNames", "contentMediaType", "contentEncoding", "$schema"] {
                o.remove(k);
            }
            if let Some(c) = o.remove("const") {
                o.insert("enum".into(), json!([c]));
            }
            if let Some(Value::Array(ex)) = o.get("examples").cloned() {
                o.remove("examples");
                if let Some(first) = ex.into_iter().next() {
                    o.insert("example".into(), first);
                }
            }
            for (flag, bound) in [("exclusiveMinimum", "minimum"), ("exclusiveMaximum", "maximum")] {
                if let Some(b) = o.get(flag).filter(|b| b.is_number()).cloned() {
                    o.insert(bound.into(), b);
                    o.insert(flag.into(), json!(true));
                }
            }
            o.values_mut().for_each(downgrade);
        }
        _ => {}
    }
}

/// The `settings` member of an execute request (`estimator::SolveSettings`; every member
/// optional, defaults as listed), referenced by `schema::ExecuteBody`. Hand-written because
/// the estimator has no utoipa; `tests::the_settings_schema_matches_the_settings` keeps it in
/// step, and each bound it states is one `SolveSettings::validate` enforces at submission.
pub fn solve_settings_schema() -> Value {
    let kind = |k: &str, description: &str, props: Value, required: &[&str]| {
        let mut p = props.as_object().cloned().unwrap_or_default();
        p.insert("kind".into(), json!({"type": "string", "enum": [k]}));
        let mut req = vec!["kind".to_string()];
        req.extend(required.iter().map(|s| s.to_string()));
        // The estimator decodes every kind with `deny_unknown_fields` (`settings::WarmStartForm`).
        json!({"type": "object", "additionalProperties": false, "description": description, "properties": p, "required": req})
    };
    let tol = |d: &str| json!({"type": "number", "exclusiveMinimum": 0, "description": d});
    json!({
        "type": "object",
        "additionalProperties": false,
        "description": "Solver settings (estimator::SolveSettings); every member optional.",
        "properties": {
            "warm_start": {
                "description": "How the GD stage is started (default sdp_batched with batch_size 10). The result's `warm_start` names the start kept and `parts[].starts` lists every start GD ran from (name, J at the start and after GD, iterations, seconds).",
                "oneOf": [
                    kind("sdp_batched", "the SDP surrogate on consecutive batches of batch_size steps, in parallel, concatenated", json!({"batch_size": {"type": "integer", "minimum": 1}}), &["batch_size"]),
                    kind("sdp_full_horizon", "the SDP surrogate over the whole horizon", json!({}), &[]),
                    kind("smoother", "the dual Kalman smoother's θ (output covariance held fixed)", json!({}), &[]),
                    kind("prior_mean", "the prior mean μ_θ (no SDP)", json!({}), &[]),
                    kind("given", "a given θ (time-major n_T·n_θ, bias appended if estimated)", json!({"theta": {"type": "array", "items": {"type": "number"}}}), &["theta"]),
                    kind("multi_start", "GD from the SDP (batched with sdp_batch_size steps, or the whole horizon when null), from the smoother and from the prior mean; the lowest final J is kept (the SDP on ties)", json!({"sdp_batch_size": {"type": ["integer", "null"], "minimum": 1}}), &[]),
                ]
            },
            "rows": {"type": "string", "enum": ["separate", "joint"], "default": "separate", "description": "each output row its own problem (in parallel) or all rows jointly"},
            "sdp": {
                "type": "object",
                "additionalProperties": false,
                "description": "The SDP stage (Clarabel).",
                "properties": {
                    "max_iter": {"type": "integer", "minimum": 1, "default": 200},
                    "tol_gap_abs": tol("absolute duality-gap tolerance (default 1e-8)"),
                    "tol_gap_rel": tol("relative duality-gap tolerance (default 1e-8)"),
                    "tol_feas": tol("feasibility tolerance (default 1e-8)"),
                    "memory_budget_bytes": {"type": "integer", "minimum": 1, "description": "refuse an SDP whose estimated solver memory exceeds this (default 4 GiB)"},
                    "parallel_batches": {"type": "boolean", "default": true},
                    "reuse_solver": {"type": "boolean", "default": true, "description": "batched reduced form: one Clarabel setup shared by consecutive batches of the same structure (data updated in place)"},
                    "form": {"type": "string", "enum": ["reduced", "split", "whole"], "default": "reduced", "description": "the smallest exact form of the SDP the solver may use: reduced (S eliminated, second-order cones only, linear in the horizon), split (the first LMI split, S an N × N PSD cone), whole (both LMIs as written); each falls back to the next larger one where it is not exact"}
                }
            },
            "gd": {
                "type": "object",
                "additionalProperties": false,
                "description": "The GD stage on the exact cost J.",
                "properties": {
                    "method": {"type": "string", "enum": ["auto", "lbfgs", "newton"], "default": "auto"},
                    "grad_tol": {"type": "number", "minimum": 0},
                    "cost_rel_tol": {"type": "number", "minimum": 0},
                    "max_iter": {"type": "integer", "minimum": 0},
                    "lbfgs_memory": {"type": "integer", "minimum": 1},
                    "wolfe_c1": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 1},
                    "wolfe_c2": {"type": "number", "exclusiveMinimum": 0, "exclusiveMaximum": 1}
                }
            },
            "time_limit_s": {"type": ["number", "null"], "exclusiveMinimum": 0, "description": "wall-time limit of the solve, s"},
            "posterior": {"type": "boolean", "default": true, "description": "compute the Laplace posterior (error bars)"},
            "noise_scale": {
                "description": "as_given: solve the problem as given; evidence: scale Σ_x and Σ_v to maximise the Laplace evidence",
                "oneOf": [kind("as_given", "the problem as given", json!({}), &[]), kind("evidence", "noise scales chosen by the evidence", json!({}), &[])]
            }
        }
    })
}

/// An error response's JSON content served as `application/problem+json`.
fn problem_content(r: &mut Value) {
    let Some(content) = r.get_mut("content").and_then(Value::as_object_mut) else { return };
    if let Some(v) = content.remove("application/json") {
        content.insert("application/problem+json".into(), v);
    }
}

fn default_description(code: &str) -> &'static str {
    match code {
        "200" => "OK",
        "201" => "created",
        "204" => "no content",
        "400" => "invalid input: the problem names the field and the reason",
        "401" => "missing or wrong bearer token",
        "404" => "not found",
        "409" => "conflict",
        "413" => "payload too large",
        "422" => "valid input the service cannot act on",
        "429" => "queue full; see Retry-After",
        "503" => "unavailable",
        _ => "response",
    }
}

#[cfg(test)]
mod tests {
    use super::{solve_settings_schema, to_openapi_3_0};
    use estimator::settings::SdpForm;
    use estimator::{GdMethod, NoiseScaleMode, SolveSettings, WarmStart};
    use serde_json::{Value, json};

    fn keys(v: &Value) -> Vec<String> {
        let mut k: Vec<String> = v.as_object().expect("object").keys().cloned().collect();
        k.sort();
        k
    }

    /// The schema lists exactly the members the settings serialise to, every warm start and
    /// noise-scale kind with its fields, every SDP form and GD method; and what the schema
    /// describes decodes.
    /// No 3.1-only construct is left in the 3.0 form of the served document.
    #[test]
    fn the_3_0_document_has_no_3_1_constructs() {
        let doc = to_openapi_3_0(crate::rest::openapi_value());
        assert_eq!(doc["openapi"], "3.0.3");
        fn walk(v: &Value, path: &str, bad: &mut Vec<String>) {
            match v {
                Value::Array(a) => a.iter().enumerate().for_each(|(i, x)| walk(x, &format!("{path}/{i}"), bad)),
                Value::Object(o) => {
                    if o.get("type").is_some_and(|t| t.is_array() || t == "null") || o.contains_key("const") {
                        bad.push(path.to_string());
                    }
                    if o.get("examples").is_some_and(Value::is_array) || o.get("exclusiveMinimum").is_some_and(Value::is_number) {
                        bad.push(path.to_string());
                    }
                    o.iter().for_each(|(k, x)| walk(x, &format!("{path}/{k}"), bad));
                }
                _ => {}
            }
        }
        let mut bad = Vec::new();
        walk(&doc, "", &mut bad);
        assert!(bad.is_empty(), "3.1 constructs left at {bad:?}");
        // Same paths and schemas as the 3.1 document.
        let full = crate::rest::openapi_value();
        assert_eq!(keys(&doc["paths"]), keys(&full["paths"]));
        assert_eq!(keys(&doc["components"]["schemas"]), keys(&full["components"]["schemas"]));
        let nullable = json!({"type": ["string", "null"], "examples": ["a"]});
        assert_eq!(to_openapi_3_0(json!({"s": nullable}))["s"], json!({"type": "string", "nullable": true, "example": "a"}));
        // `complete`'s nullable form comes back as 3.0 writes it.
        let any_of = json!({"description": "d", "anyOf": [{"type": "number", "format": "double", "minimum": 0}, {"type": "null"}]});
        assert_eq!(to_openapi_3_0(json!({"s": any_of}))["s"], json!({"description": "d", "type": "number", "format": "double", "minimum": 0, "nullable": true}));
        let to_ref = json!({"oneOf": [{"$ref": "#/components/schemas/X"}, {"type": "null"}]});
        assert_eq!(to_openapi_3_0(json!({"s": to_ref}))["s"], json!({"oneOf": [{"$ref": "#/components/schemas/X"}], "nullable": true}));
    }

    /// Every nullable schema of the served document is `anyOf` with `{"type": "null"}`, never a
    /// `type` list (schemathesis 4.3.2's coverage phase crashes on a list beside `format`; see
    /// `nullable_as_any_of`); parameters are never null, so theirs have a plain `type`.
    #[test]
    fn no_schema_of_the_document_has_a_type_list() {
        let doc = crate::rest::openapi_value();
        fn walk(v: &Value, path: &str, lists: &mut Vec<String>) {
            match v {
                Value::Array(a) => a.iter().enumerate().for_each(|(i, x)| walk(x, &format!("{path}/{i}"), lists)),
                Value::Object(o) => {
                    if o.get("type").is_some_and(Value::is_array) {
                        lists.push(path.to_string());
                    }
                    o.iter().filter(|(k, _)| !matches!(k.as_str(), "default" | "example" | "examples" | "enum" | "const")).for_each(|(k, x)| walk(x, &format!("{path}/{k}"), lists));
                }
                _ => {}
            }
        }
        let mut lists = Vec::new();
        walk(&doc, "", &mut lists);
        assert!(lists.is_empty(), "type lists at {lists:?}");
        // The stream values: numbers or null (a gap), as the run decoder takes them.
        let values = &doc["components"]["schemas"]["Stream"]["properties"]["values"]["items"]["items"];
        assert_eq!(values["anyOf"], json!([{"type": "number", "format": "double"}, {"type": "null"}]), "{values}");
        let p = &doc["components"]["schemas"]["BaselineSettings"]["properties"]["prefilter_sample_rate_hz"];
        assert!(p["description"].is_string() && p["anyOf"][1] == json!({"type": "null"}), "{p}");
    }

    #[test]
    fn the_settings_schema_matches_the_settings() {
        let schema = solve_settings_schema();
        let defaults = serde_json::to_value(SolveSettings::default()).unwrap();
        assert_eq!(keys(&schema["properties"]), keys(&defaults));
        for member in ["sdp", "gd"] {
            assert_eq!(keys(&schema["properties"][member]["properties"]), keys(&defaults[member]), "{member}");
        }
        let variants = |member: &str| -> Vec<(String, Vec<String>)> {
            schema["properties"][member]["oneOf"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| (v["properties"]["kind"]["enum"][0].as_str().unwrap().to_string(), keys(&v["properties"])))
                .collect()
        };
        let starts = [
            WarmStart::SdpBatched { batch_size: 3 },
            WarmStart::SdpFullHorizon,
            WarmStart::Smoother,
            WarmStart::PriorMean,
            WarmStart::Given { theta: vec![1.0] },
            WarmStart::MultiStart { sdp_batch_size: Some(5) },
        ];
        let listed = variants("warm_start");
        assert_eq!(listed.len(), starts.len());
        for w in &starts {
            let v = serde_json::to_value(w).unwrap();
            let kind = v["kind"].as_str().unwrap();
            let found = listed.iter().find(|(k, _)| k == kind).unwrap_or_else(|| panic!("warm start {kind} not in the schema"));
            assert_eq!(found.1, keys(&v), "{kind}");
            let back: WarmStart = serde_json::from_value(v.clone()).unwrap();
            assert_eq!(&back, w);
        }
        for n in [NoiseScaleMode::AsGiven, NoiseScaleMode::Evidence] {
            let v = serde_json::to_value(&n).unwrap();
            assert!(variants("noise_scale").iter().any(|(k, f)| k == v["kind"].as_str().unwrap() && *f == keys(&v)), "{v}");
        }
        let forms: Vec<Value> = [SdpForm::Reduced, SdpForm::Split, SdpForm::Whole].iter().map(|f| serde_json::to_value(f).unwrap()).collect();
        assert_eq!(schema["properties"]["sdp"]["properties"]["form"]["enum"].as_array().unwrap(), &forms);
        let methods: Vec<Value> = [GdMethod::Auto, GdMethod::Lbfgs, GdMethod::Newton].iter().map(|m| serde_json::to_value(m).unwrap()).collect();
        assert_eq!(schema["properties"]["gd"]["properties"]["method"]["enum"].as_array().unwrap(), &methods);
        assert_eq!(schema["properties"]["sdp"]["properties"]["form"]["default"], serde_json::to_value(SdpForm::default()).unwrap());
    }

    /// Each warm-start and noise-scale kind says `additionalProperties: false`, and the decoder
    /// holds to it: a member the kind does not have is a 400 naming that member.
    #[test]
    fn tagged_settings_admit_no_other_members() {
        let schema = solve_settings_schema();
        for member in ["warm_start", "noise_scale"] {
            for variant in schema["properties"][member]["oneOf"].as_array().unwrap() {
                assert_eq!(variant["additionalProperties"], json!(false), "{member}: {variant}");
                let mut v = json!({"kind": variant["properties"]["kind"]["enum"][0]});
                for (k, p) in variant["properties"].as_object().unwrap() {
                    if k != "kind" {
                        v[k] = if p["type"] == "array" { json!([1.0]) } else { json!(2) };
                    }
                }
                v["zz_unknown"] = json!(1);
                let body = json!({"inputs": {"problem": {}}, "settings": {member: v}});
                let e = crate::exec::decode_execute("sdpgd", &body).expect_err(&body.to_string());
                assert_eq!(e.field(), Some(format!("settings.{member}.zz_unknown").as_str()), "{e}");
            }
        }
    }
}
