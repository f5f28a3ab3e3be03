//! The browser view: a small single-page UI (plain ES modules, SVG and canvas, no third-party
//! code) compiled into the binary, so a server on a vessel with no network still serves it.
//!
//! `GET /` returns the page to browsers ([`wants_html`]: content negotiation on `Accept`, or
//! `?f=html`) and the OGC landing document to everyone else; the assets live under `/ui/`.
//! Neither needs the bearer token: the page asks for it and sends it with every API call.

use axum::Router;
use axum::extract::Path;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;

use crate::error::ApiError;

/// One compiled-in file.
struct Asset {
    name: &'static str,
    content_type: &'static str,
    body: &'static [u8],
}

macro_rules! asset {
    ($name:literal, $ty:literal) => {
        Asset { name: $name, content_type: $ty, body: include_bytes!(concat!("../web/", $name)) }
    };
}

/// Everything under `server/web/` (a test checks that none is missing from this list).
const ASSETS: &[Asset] = &[
    asset!("index.html", "text/html; charset=utf-8"),
    asset!("style.css", "text/css; charset=utf-8"),
    asset!("app.js", "text/javascript; charset=utf-8"),
    asset!("api.js", "text/javascript; charset=utf-8"),
    asset!("format.js", "text/javascript; charset=utf-8"),
    asset!("jobs.js", "text/javascript; charset=utf-8"),
    asset!("job.js", "text/javascript; charset=utf-8"),
    asset!("profile.js", "text/javascript; charset=utf-8"),
    asset!("map.js", "text/javascript; charset=utf-8"),
    asset!("runs.js", "text/javascript; charset=utf-8"),
    asset!("favicon.svg", "image/svg+xml"),
];

/// Same-origin only: no inline script, no external host (the page must work offline anyway).
const CSP: &str = "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; script-src 'self'; connect-src 'self'; \
                   object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// The `/ui/{file}` routes (mounted outside the bearer-token check).
pub fn router<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new().route("/ui/{file}", get(ui_file))
}

async fn ui_file(headers: HeaderMap, Path(file): Path<String>) -> Result<Response, ApiError> {
    let a = ASSETS
        .iter()
        .find(|a| a.name == file && a.name != "index.html")
        .ok_or_else(|| ApiError::NotFound { what: "ui file", id: file.chars().take(100).collect() })?;
    Ok(serve(a, &headers))
}

/// The page itself (for `GET /` when [`wants_html`]).
pub fn index(headers: &HeaderMap) -> Response {
    serve(&ASSETS[0], headers)
}

fn serve(a: &Asset, req: &HeaderMap) -> Response {
    let etag = etag(a.body);
    let fresh = req.get(header::IF_NONE_MATCH).and_then(|v| v.to_str().ok()).is_some_and(|v| v.split(',').any(|t| t.trim() == etag));
    let mut r = if fresh { StatusCode::NOT_MODIFIED.into_response() } else { a.body.into_response() };
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(a.content_type));
    // Revalidate every time (cheap: a 304), so a new binary's UI is never mixed with an old one.
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    if let Ok(v) = HeaderValue::from_str(&etag) {
        h.insert(header::ETAG, v);
    }
    h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CSP));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    h.insert(header::REFERRER_POLICY, HeaderValue::from_static("no-referrer"));
    h.insert(header::VARY, HeaderValue::from_static("Accept"));
    r
}

/// A strong ETag: FNV-1a 64 of the bytes (the assets are fixed at compile time).
fn etag(body: &[u8]) -> String {
    let h = body.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(*b)).wrapping_mul(0x100_0000_01b3));
    format!("\"{h:016x}\"")
}

/// Whether a request for `/` wants the page rather than the JSON landing document: `f=html`
/// (`f=json` the other way, as OGC API servers do), else `Accept` ranks `text/html` strictly
/// above `application/json` (so a browser's `text/html,…,*/*;q=0.8` gets the page, and `*/*`,
/// no `Accept` or `application/json` — OWSLib, curl — get JSON).
pub fn wants_html(headers: &HeaderMap, query: Option<&str>) -> bool {
    if let Some(q) = query {
        for pair in q.split('&') {
            match pair {
                "f=html" => return true,
                "f=json" => return false,
                _ => {}
            }
        }
    }
    let Some(accept) = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()) else {
        return false;
    };
    quality(accept, "text", "html") > quality(accept, "application", "json")
}

/// The q-value `accept` gives `kind/sub`: the most specific matching range wins (RFC 9110 §12.5.1).
fn quality(accept: &str, kind: &str, sub: &str) -> f32 {
    let mut best: Option<(u8, f32)> = None;
    for range in accept.split(',') {
        let mut parts = range.split(';');
        let media = parts.next().unwrap_or("").trim().to_ascii_lowercase();
        let q = parts
            .filter_map(|p| p.trim().strip_prefix("q=").or_else(|| p.trim().strip_prefix("Q=")))
            .find_map(|v| v.trim().parse::<f32>().ok())
            .unwrap_or(1.0);
        let (t, s) = media.split_once('/').unwrap_or((media.as_str(), ""));
        let specificity = if t == kind && s == sub {
            2
        } else if t == kind && s == "*" {
            1
        } else if t == "*" && s == "*" {
            0
        } else {
            continue;
        };
        if best.is_none_or(|(b, _)| specificity > b) {
            best = Some((specificity, q));
        }
    }
    best.map_or(0.0, |(_, q)| q)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn accept(v: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::ACCEPT, HeaderValue::from_str(v).unwrap());
        h
    }

    #[test]
    fn browsers_get_the_page_and_api_clients_json() {
        let chromium = "text/html,application/xhtml+xml,application/xml;q=0.9,image/avif,image/webp,image/apng,*/*;q=0.8";
        let firefox = "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8";
        assert!(wants_html(&accept(chromium), None));
        assert!(wants_html(&accept(firefox), None));
        assert!(!wants_html(&accept("application/json"), None));
        assert!(!wants_html(&accept("*/*"), None));
        assert!(!wants_html(&HeaderMap::new(), None));
        assert!(!wants_html(&accept("application/json, text/html;q=0.5"), None));
        assert!(!wants_html(&accept("text/html;q=0.5, application/json"), None));
        assert!(wants_html(&accept("text/html, application/json;q=0.9"), None));
        assert!(!wants_html(&accept("text/*;q=0.1, */*"), None));
        assert!(!wants_html(&accept("text/html;q=0"), None));
    }

    #[test]
    fn the_f_parameter_overrides_accept() {
        assert!(wants_html(&accept("application/json"), Some("f=html")));
        assert!(!wants_html(&accept("text/html"), Some("x=1&f=json")));
        assert!(wants_html(&accept("text/html"), Some("x=1")));
    }

    #[test]
    fn every_file_under_web_is_served() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("web");
        for e in std::fs::read_dir(&dir).unwrap() {
            let name = e.unwrap().file_name().into_string().unwrap();
            assert!(ASSETS.iter().any(|a| a.name == name), "server/web/{name} is not in web::ASSETS");
        }
    }

    #[test]
    fn etags_differ_with_content() {
        assert_ne!(etag(b"a"), etag(b"b"));
        assert_eq!(etag(b"abc"), etag(b"abc"));
    }
}
