//! The OpenAPI document: utoipa's generation from the handlers' annotations
//! ([`crate::rest::ApiDoc`]), completed with what is the same for every operation and so is
//! stated once here: the bearer security scheme (and which operations are open), errors as
//! `application/problem+json`, the 401 of every protected operation, the 400 of every operation
//! with query / header parameters or a body, the 413 of every operation with a body, and
//! parameters that are absent rather than null.

use serde_json::{Value, json};

/// Operations that need no token (`auth` in `rest::router` wraps all the others).
pub const OPEN_PATHS: &[&str] = &["/", "/conformance", "/healthz", "/readyz", "/metrics", "/openapi.json"];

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
                    if let Some(Value::Array(types)) = p.pointer_mut("/schema/type") {
                        types.retain(|t| t != "null");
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
    doc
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
