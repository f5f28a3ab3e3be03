//! Generated sections of the repository's reports.
//!
//! `docs/validation.md` is written by two commands: `sdpgd accuracy` (simulated runs, the
//! thesis' Tables 7-1 to 7-4) and `sdpgd validate` (the recorded runs in `../shared`). Each owns
//! one section between markers and rewrites only that section, so either can be re-run alone:
//!
//! ```text
//! <!-- BEGIN GENERATED: accuracy -->
//! ...
//! <!-- END GENERATED: accuracy -->
//! ```
use std::path::Path;

fn markers(key: &str) -> (String, String) {
    (format!("<!-- BEGIN GENERATED: {key} -->"), format!("<!-- END GENERATED: {key} -->"))
}

/// `text` with the section `key` replaced by `body` (appended at the end when absent).
///
/// Errors when the markers are unbalanced (a BEGIN without its END, or the reverse), rather than
/// guessing where the section ends.
pub fn replace_section(text: &str, key: &str, body: &str) -> anyhow::Result<String> {
    let (begin, end) = markers(key);
    let body = body.trim_end_matches('\n');
    let block = format!("{begin}\n{body}\n{end}");
    match (text.find(&begin), text.find(&end)) {
        (Some(b), Some(e)) if e > b => Ok(format!("{}{block}{}", &text[..b], &text[e + end.len()..])),
        (None, None) => {
            let mut out = text.trim_end_matches('\n').to_string();
            if !out.is_empty() {
                out.push_str("\n\n");
            }
            out.push_str(&block);
            out.push('\n');
            Ok(out)
        }
        _ => anyhow::bail!("section `{key}`: unbalanced markers `{begin}` / `{end}`"),
    }
}

/// Rewrites the section `key` of the file at `path` (created when missing) with `body`.
pub fn write_section(path: &Path, key: &str, body: &str) -> anyhow::Result<()> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => anyhow::bail!("reading {}: {e}", path.display()),
    };
    let out = replace_section(&text, key, body).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    std::fs::write(path, out).map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn appends_then_replaces_only_its_own_section() {
        let t = replace_section("# Validation\n\nintro\n", "accuracy", "table A").unwrap();
        let t = replace_section(&t, "recorded", "table R").unwrap();
        let t = replace_section(&t, "accuracy", "table A2\n").unwrap();
        assert!(t.starts_with("# Validation\n\nintro\n\n<!-- BEGIN GENERATED: accuracy -->\ntable A2\n"));
        assert!(t.contains("table R") && !t.contains("table A\n"));
        assert_eq!(t.matches("BEGIN GENERATED").count(), 2);
    }

    #[test]
    fn unbalanced_markers_are_an_error() {
        let t = "<!-- BEGIN GENERATED: accuracy -->\nno end";
        assert!(replace_section(t, "accuracy", "x").is_err());
    }
}
